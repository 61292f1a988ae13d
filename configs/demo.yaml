# make demo: the thesis's central claim on a CPU in minutes, with a CPU-sized network.
# Synthesises (once, cached under data/demo) a stereo set of one glass object -- TOD's bottle_0 -- at half
# TOD's resolution (640x360): every training frame has its own table (texture families 1-10, a new
# instance per pose sequence), placement and light; the held-out texture 0 (wood) is never seen in
# training. bottle_0 because its pose is fixed by its silhouette and refraction; mug_0, whose azimuth
# only its glass handle shows, is the harder case (benchmarks/RESULTS.md: the same recipe leaves its
# keypoints ~20 px off). Trains the single-view network -- the CPU-sized variant of PVNet-ResNet18 (width
# 0.25, output stride 16, the light head; labelled "/cpu" in every table) -- on the images of both cameras,
# each alone (system parallel, as the thesis trains Parallel's network; `system=mono` trains on the left
# images only), for a fixed number of optimiser steps, then evaluates the same weights on the held-out
# texture twice: as Mono-18/cpu (left view + PnP) and as Parallel-18/cpu (each view through the network,
# then the joint stereo PnP). fp32 throughout, so the numbers are the same on CPUs with and without bf16.
name: demo
system: parallel        # both cameras' images: the right view as strong as the left (benchmarks/RESULTS.md)
seed: 0                 # 0 .. 2**32-1 (every numeric key's range: docs/training.md, Ranges)
model:
  backbone: resnet18
  num_keypoints: 9
  width: 0.25           # the CPU-sized variant: ~1/16 of the thesis network's arithmetic
  output_stride: 16
  head_stride: 2        # the decoder's last 3x3 convolution at 1/2 resolution: half the cost of a training step
  pretrained: null      # ImageNet weights exist for the full-width network only (and need a download)
data:
  root: data/demo
  object: bottle_0
  test_texture: 0
  val_fraction: 0.1
  max_val_samples: 12
  max_test_samples: 30
  cache: true
train:
  epochs: 1000          # an upper bound: the run is sized by max_steps
  max_steps: 3200
  lr_schedule: onecycle
  warmup_fraction: 0.15
  max_minutes: null
  overwrite: true        # the demo retrains into its own run folder each time
  batch_size: 8
  optimizer: adam
  lr: 3.0e-3
  val_every: 25
  checkpoint_every: 5
  log_every: 20
  precision: fp32
  out_dir: runs
augment:
  enabled: true
  scale_range: [0.8, 1.2]
  rotation_deg: 15.0     # 0..180
  blur_p: 0.2
  background_p: 0.5
  crop_px: [96, 128]    # ints in [16, 4096]; object-centred crops (and 30% anywhere): a twentieth of a 640x360 image per step
eval:
  priors: true
  overlays: 4
synth:
  objects: [bottle_0]
  textures: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
  texture_per_pose: true
  poses: 24             # training textures: 24 one-frame sequences each
  frames: 1
  test_poses: 10        # held-out texture: 10 sequences of 3 frames, each a new table instance, placement and light
  test_frames: 3
  scale: 0.5            # 0.05..4 of TOD's 1280x720
  workers: 2
  calibration_poses: 40  # fresh held-out-texture sequences (another seed) that mvpvnet-calibrate fits the
  calibration_frames: 3  # confidence, the validity gate and the pose covariance on: never test frames
  calibration_seed: 7
