# @package _global_
# Classical fusion of a synthetic scene with the Kinect-like depth noise model switched on.
defaults:
  - override /dataset: synthetic
  - override /backend: dense

dataset:
  noise: true
grid:
  voxel_size: 0.04
