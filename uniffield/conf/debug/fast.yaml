# @package _global_
# Makes any run finish in seconds: few small frames, coarse voxels, few steps.
dataset:
  max_frames: 8
grid:
  voxel_size: 0.08
trainer:
  max_steps: 2
render:
  views: 1
