# UniFField's generic folder layout for your own recordings (see docs/data.md).
name: folder
root: null            # folder with rgb/, depth/, poses.txt, intrinsics.txt [, config.yaml]; required
scene: null           # not used (the folder is one sequence); must stay null
stride: 1             # use every stride-th frame (of the poses.txt lines)
max_frames: null      # stop after this many frames (null: all)
depth_scale: null     # raw depth PNG units per metre; null: config.yaml's, else 1000 (millimetres)
pose_convention: null # camera axes of poses.txt: opencv | opengl; null: config.yaml's, else opencv
pose_type: null       # camera_to_world | world_to_camera; null: config.yaml's, else camera_to_world
gt_mesh: null         # optional ground-truth mesh file (PLY) to score against
