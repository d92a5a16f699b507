# Microsoft 7-Scenes sequence folder (see docs/data.md).
name: sevenscenes
root: null          # folder with frame-NNNNNN.{color.jpg,depth.png,pose.txt}; required
stride: 1           # use every stride-th frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: 1000.0 # raw depth units per metre (7-Scenes: millimetres)
