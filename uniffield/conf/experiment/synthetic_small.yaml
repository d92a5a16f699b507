# @package _global_
# The CPU configuration: trains a useful model on a 2-core machine in at most 90 minutes.
# uniffield train experiment=synthetic_small
defaults:
  - override /dataset: synthetic
  - override /encoder: cnn_small
  - override /refiner: unet3d
  - override /head: mlp
  - override /teacher: label_embedding
  - override /renderer: volsdf
  - override /uncertainty: heteroscedastic
  - override /trainer: cpu

encoder:
  out_channels: 16
  stride: 4
  width: 16
refiner:
  out_channels: 16
  base_channels: 8
  depth: 2
  dropout: 0.1         # trained in, so that MC dropout can use the same weights
renderer:
  beta_init: 0.03      # sharp from the start: the fused prior is already a good surface
  n_stratified: 64
  n_surface: 32
  far: 6.0
data:
  train_scenes: 24
  val_scenes: 2
  samples_per_scene: 8
  m_ref: 10
  m_tgt: 2
  n_rays: 256
  voxel_size: 0.08
  crop: [40, 40, 32]
  scene_overrides:
    num_frames: 40
    width: 160
    height: 120
    noise: true
optim:
  lr: 5.0e-4
trainer:
  max_steps: 1600
  val_check_interval: 400
  check_val_every_n_epoch: null
  limit_val_batches: 2
