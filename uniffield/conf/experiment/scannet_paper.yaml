# @package _global_
# The paper's GPU configuration: ScanNet, 4 cm voxels, 240x240x96 crops, 512-d MaskCLIP teacher
# from the user's ONNX file, multi-GPU DDP.
# uniffield train experiment=scannet_paper dataset.root=/data/scannet/scans teacher.path=maskclip.onnx
defaults:
  - override /dataset: scannet
  - override /encoder: resnet_fpn
  - override /refiner: unet3d
  - override /head: mlp
  - override /teacher: maskclip_onnx
  - override /renderer: volsdf
  - override /uncertainty: heteroscedastic
  - override /trainer: ddp

encoder:
  out_channels: 32
  stride: 4
refiner:
  out_channels: 32
  base_channels: 32
  depth: 3
  dropout: 0.1
renderer:
  n_stratified: 64
  n_surface: 32
data:
  train_scenes: 1201      # ScanNet v2 train
  val_scenes: 312
  samples_per_scene: 1
  m_ref: 20
  m_tgt: 4
  n_rays: 1024
  voxel_size: 0.04
  crop: [240, 240, 96]
  num_workers: 8
  scene_overrides:
    stride: 10
trainer:
  max_steps: 200000
  val_check_interval: 2000
