# @package _global_
# Makes any run finish in seconds: few frames, coarse voxels, one novel view.
max_frames: 8
grid:
  voxel_size: 0.08
render:
  views: 1
