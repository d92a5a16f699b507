# @package _global_
# The real 7-Scenes "redkitchen" sequence, scored against Open3D's VoxelBlockGrid fusion.
# Give the folder: uniffield fuse experiment=sevenscenes_kitchen dataset.root=/path/to/redkitchen
defaults:
  - override /dataset: sevenscenes
  - override /backend: dense

grid:
  voxel_size: 0.04
metrics:
  reference: open3d
