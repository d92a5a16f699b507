# Microsoft 7-Scenes (see docs/data.md).
name: sevenscenes
root: null          # a sequence folder (frame-NNNNNN.{color,depth,pose}), or a scene folder of seq-NN folders; required
scene: null         # in a scene folder: sequence index (into the split's sorted list) or name (seq-01)
split: null         # in a scene folder: train / test (TrainSplit.txt / TestSplit.txt), null: all
stride: 1           # use every stride-th frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: 1000.0 # raw depth units per metre (7-Scenes: millimetres)
gt_mesh: null       # optional ground-truth mesh file (PLY) to score against
fx: null            # explicit intrinsics in pixels (all four of fx, fy, cx, cy, or none); win over camera-intrinsics.txt
fy: null            # explicit focal length y, pixels
cx: null            # explicit principal point x, pixels
cy: null            # explicit principal point y, pixels
strict: false       # true: no camera-intrinsics.txt (in the sequence folder or its parent) and no fx..cy is an error, not a warning + the Kinect default
