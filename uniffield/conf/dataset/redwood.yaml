# Open3D reconstruction-system layout / Redwood data sets (see docs/data.md).
name: redwood
root: null          # folder with image/ (or rgb/, color/), depth/ and a .log trajectory; required
scene: null         # not used (the folder is one sequence); must stay null
stride: 1           # use every stride-th frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: 1000.0 # raw depth units per metre (Redwood / Open3D: millimetres)
intrinsics: null    # Open3D intrinsic JSON; null: root/camera_intrinsic.json, else PrimeSense default
trajectory: null    # the .log trajectory (camera-to-world); null: <root name>.log, trajectory.log, traj.log, *-traj.log, else the only *.log in root
gt_mesh: null       # optional ground-truth mesh file (PLY) to score against
strict: false       # true: no intrinsics file (dataset.intrinsics unset, no root/camera_intrinsic.json) is an error, not a warning + the PrimeSense default
