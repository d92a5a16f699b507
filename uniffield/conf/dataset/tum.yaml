# TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt, associated by timestamp (see docs/data.md).
name: tum
root: null          # a sequence folder (rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/), or a folder of them; required
scene: null         # in a folder of sequences: index into the sorted names, or a name
camera: auto        # auto (fr1/fr2/fr3 from the folder name rgbd_dataset_freiburgN_*, else intrinsics.txt), fr1, fr2, fr3, ros, file
fx: null            # explicit intrinsics in pixels (all four of fx, fy, cx, cy, with camera=auto); null: from camera
fy: null            # explicit focal length y, pixels
cx: null            # explicit principal point x, pixels
cy: null            # explicit principal point y, pixels
max_time_diff: 0.02 # seconds: rgb/depth pairs and ground-truth samples must be closer than this (associate.py)
pose_interpolation: nearest  # nearest: ground-truth sample nearest the depth time; linear: lerp + slerp of the two neighbours
stride: 1           # use every stride-th associated frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: 5000.0 # raw depth units per metre (TUM: 5000)
gt_mesh: null       # optional ground-truth mesh file (PLY) to score against
