# @package _global_
# Makes any run finish in seconds: few frames, coarse voxels, one novel view; for training a
# couple of steps on tiny scenes. (Keys a subcommand does not use are ignored by it.)
max_frames: 8
grid:
  voxel_size: 0.08
render:
  views: 1
data:
  train_scenes: 2
  val_scenes: 1
  samples_per_scene: 1
  m_ref: 4
  m_tgt: 1
  n_rays: 64
  voxel_size: 0.16
  crop: [16, 16, 16]
  scene_overrides:
    num_frames: 6
    width: 64
    height: 48
trainer:
  max_steps: 2
  limit_val_batches: 1
  val_check_interval: 2
  log_every_n_steps: 1
