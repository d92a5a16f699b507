# ScanNet export layout: color/N.jpg, depth/N.png (mm), pose/N.txt, intrinsic/ (see docs/data.md).
name: scannet
root: null          # a scene folder (color/, depth/, pose/, intrinsic/), or a scans/ folder of scene folders; required
scene: null         # in a scans/ folder: scene index (into the split's sorted list) or name (scene0000_00)
split: null         # in a scans/ folder: train / val / test (scannetv2_<split>.txt in root or its parent), null: all
stride: 1           # use every stride-th frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: 1000.0 # raw depth units per metre (ScanNet: millimetres)
gt_mesh: null       # ground-truth mesh to score against; null: <scene>_vh_clean_2.ply in the scene folder if present
