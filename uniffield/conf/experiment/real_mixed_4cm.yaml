# @package _global_
# Synthetic scenes mixed with real scans at 4 cm voxels (docs/training.md, "Training on real scans"):
# the CPU model of experiment=synthetic_small; half of the training samples from the 7-Scenes
# kitchen and the TUM teddy (ground truth: the Atlas fusion of all their frames, no feature loss),
# validated on one synthetic scene and on the TUM desk (rpy_b), a scene never trained on.
# uniffield train experiment=real_mixed_4cm
# The paths are relative to the working folder (the repository root, where ../shared/data holds
# the scans); point them elsewhere, e.g.
#   'data.real=[{name:sevenscenes,root:/data/7scenes/redkitchen/seq-01,stride:2}]'
#   'data.val_real=[{name:tum,root:/data/tum/rgbd_dataset_freiburg1_rpy}]'
defaults:
  - synthetic_small
  - _self_

data:
  voxel_size: 0.04
  crop: [40, 40, 32]     # 1.6 x 1.6 x 1.28 m
  image_size: [160, 120] # the real 640x480 frames at the synthetic size (intrinsics scaled)
  real:
    - {name: sevenscenes, root: ../shared/data/7scenes-redkitchen, stride: 2}
    - {name: tum, root: ../shared/data/rgbd_dataset_freiburg3_teddy}
  real_fraction: 0.5
  real_ref_spacing: 3    # teddy: crop coverage by the references 0.82 -> 0.85, worst 0.22 -> 0.40
  real_gt_depth_max: 3.0
  val_scenes: 1
  val_real:
    - {name: tum, root: ../shared/data/rgbd_dataset_freiburg1_rpy_b}
trainer:
  limit_val_batches: 2   # the synthetic val scene and the desk
