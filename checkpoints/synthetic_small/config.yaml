# The composed training config of the shipped checkpoint: its last stage (stage 4, the TSDF head
# fine-tuned under the do-no-harm gate, see README.md; the config is stored in model.ckpt too).
dataset:
  name: synthetic
  split: test
  scene: 0
  root: null
  num_frames: 60
  width: 640
  height: 480
  fx: null
  fy: null
  noise: false
  noise_scale: 1.0
  sensor: null
  appearance: basic
  depth_max: 10.0
  cache: true
encoder:
  name: cnn_small
  out_channels: 16
  stride: 4
  width: 16
  weights: null
refiner:
  name: unet3d
  out_channels: 16
  base_channels: 8
  depth: 2
  dropout: 0.1
  norm: batch
  upsample: trilinear
  weights: null
head:
  name: mlp
  hidden: 64
  layers: 2
  activation: relu
  feature_output: none
  logvar_range:
  - -10.0
  - 10.0
  weights: null
teacher:
  name: label_embedding
  text_encoder: minilm
  class_names: null
  patch: 16
  reference_width: null
  smoothing: bilinear
  unlabeled: zero
  normalize: true
renderer:
  name: volsdf
  beta_init: 0.03
  beta_min: 0.0001
  learn_beta: true
  n_stratified: 64
  n_surface: 32
  surface_sigma: 0.05
  near: 0.05
  far: 6.0
  chunk: 4096
  logvar_mode: logvar
  normalize_depth: false
uncertainty:
  name: heteroscedastic
  p: 0.5
  reduction: mean
  seed: null
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 400
  log_every_n_steps: 10
  val_check_interval: 400
  check_val_every_n_epoch: null
  limit_val_batches: 2
out: runs/s16/g8b
seed: 0
resume: null
init_from: runs/s16/old_synthetic_small.ckpt
ema_decay: 0.99
checkpoint_every: 100
progress: false
debug_weight_digest: false
max_frames: null
model:
  depth_guidance: true
  guidance_prior: true
  truncation: 3.0
  depth_min: 0.1
  depth_max: 5.0
  indicator_groups: 1
  unobserved_tsdf: 0.5
  occluded_tsdf: null
  image_size: null
  prior_weight: 1
  prior_weight_rgb: same
data:
  train_scenes: 24
  val_scenes: 2
  samples_per_scene: 8
  m_ref: 10
  m_tgt: 2
  n_rays: 256
  voxel_size: 0.08
  crop:
  - 40
  - 40
  - 32
  num_workers: 0
  scene_overrides:
    num_frames: 40
    width: 160
    height: 120
    noise: true
  real: []
  real_fraction: 0.0
  val_real: []
  image_size: null
  real_ref_spacing: 0
  real_gt_depth_max: 3.0
loss:
  rgb: 1.0
  feature: 0.5
  tsdf: 1.0
  tsdf_voxels: 1.0
  tsdf_voxel_samples: 2048
optim:
  lr: 0.0005
  weight_decay: 0.0
  trainable:
  - heads.tsdf
grid:
  voxel_size: 0.08
render:
  views: 0
