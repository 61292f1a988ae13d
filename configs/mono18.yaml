# Mono-18: the original monocular PVNet (ResNet18), trained and evaluated on left images only.
# Thesis §4.3 protocol: 150 epochs, best checkpoint by validation ADD(-S) and Mask AP70,
# leave-one-texture-out with a seeded 15% validation split. Optimiser settings follow the
# original PVNet code (Adam, lr 1e-3 halved every 20 epochs from epoch 20).
name: mono18
system: mono
seed: 0                 # 0 .. 2**32-1 (every numeric key's range: docs/training.md, Ranges)
model:
  backbone: resnet18
  num_keypoints: 9
  pretrained: imagenet   # torchvision's ImageNet weights, fetched once into the torch hub cache (offline: model.pretrained=PATH)
data:
  root: data/tod
  object: mug_0
  test_texture: 0
  val_fraction: 0.15
train:
  epochs: 150
  batch_size: 8
  optimizer: adam
  lr: 1.0e-3
  weight_decay: 0.0
  lr_milestones: [20, 40, 60, 80, 100, 120]
  lr_gamma: 0.5
  val_every: 5
  precision: auto
augment:
  enabled: true
  brightness: 0.25
  contrast: 0.25
  saturation: 0.25
  hue: 0.04
  blur_p: 0.3
  blur_sigma_px: [0.5, 1.5]  # px, each in (0, 20]
  scale_range: [0.8, 1.2]
  rotation_deg: 30.0     # 0..180
  background_p: 0.5
  background_dir: null
eval:
  priors: true
