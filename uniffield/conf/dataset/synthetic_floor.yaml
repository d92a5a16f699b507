# A procedural multi-room building floor (uniffield.data.synthetic.floor.SyntheticFloor, issue #15):
# rows of rectangular rooms (walls 0.1 m thick, 2.7 m ceiling) joined by 0.9 x 2.1 m door openings,
# every room reachable, exterior walls closed, furnished by the single-room generator, and one
# open scan path through every room and door at about 1.4 m height. Exact ground truth: the frames
# are ray cast (Open3D) from the very mesh gt_mesh() returns; sdf() / gt_tsdf() are analytic.
# World frame: z up, floor at z = 0, the floor's outer rectangle [0, W] x [0, D], metres.
# Frames are rendered on demand (no disk cache), about 0.3 s each at 640 x 480 on one CPU core;
# building the scene (mesh and ray-casting scene, once) takes a few seconds.
# Every key below is a constructor argument.
name: synthetic_floor
# Generator seed (>= 0); the same seed, rooms and size always give the same floor and path.
seed: 0
# Number of rooms (>= 2); they are laid out in the most nearly square grid of rows that fits.
rooms: 6
# [width, depth] of the floor's outer rectangle in metres; every room is at least 3 m a side,
# so each row needs 3.1 m per room along the width and each row 3.1 m of the depth.
size: [30.0, 20.0]
# Number of frames, evenly spaced along the scan path (the default floor's path is about 55 m
# long: about 10 cm between frames at 600).
num_frames: 600
# Image width in pixels.
width: 640
# Image height in pixels.
height: 480
# Focal length in pixels (square pixels); null = 577 * width / 640 (ScanNet's depth camera).
fx: null
# Hits farther than this (metres, along the optical axis) get no depth, label or colour.
depth_max: 10.0
