# make demo: a few minutes on a laptop-class CPU. Synthesises (once, cached under data/demo) a small
# stereo set of one object over five procedural textures at half TOD's resolution (640x360),
# trains the MONO network on textures 3, 4, 6, 8 (clutter, colour noise, marble, bokeh) and evaluates it on the
# held-out texture 0 (wood) twice: as Mono-18 (left view + PnP) and as Parallel-18 (the same
# weights on each view + the stereo PnP).
name: demo
system: mono
seed: 0
model:
  backbone: resnet18
  num_keypoints: 9
data:
  root: data/demo
  object: mug_0
  test_texture: 0
  val_fraction: 0.15
  max_val_samples: 8
  max_test_samples: 30
  cache: true
train:
  epochs: 60
  max_minutes: 11.0
  overwrite: true        # the demo retrains into its own run folder each time
  batch_size: 8
  optimizer: adam
  lr: 1.0e-3
  lr_milestones: [40, 52]
  lr_gamma: 0.3
  val_every: 100
  checkpoint_every: 5
  log_every: 5
  precision: auto
  out_dir: runs
augment:
  enabled: true
  scale_range: [0.8, 1.2]
  rotation_deg: 15.0
  blur_p: 0.2
  background_p: 0.5
  crop_px: [128, 160]   # crops (70% around the object): 11x fewer pixels per step than 640x360 images
eval:
  priors: true
  overlays: 4
synth:
  objects: [mug_0]
  textures: [0, 3, 4, 6, 8]
  poses: 2
  frames: 24
  scale: 0.5
