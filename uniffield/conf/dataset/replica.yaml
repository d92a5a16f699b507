# Replica renders as distributed with NICE-SLAM (see docs/data.md).
name: replica
root: null          # a scene folder (results/, traj.txt) or the Replica folder of scene folders; required
scene: null         # in the Replica folder: scene name (room0) or index into the sorted scenes
stride: 1           # use every stride-th frame
max_frames: null    # stop after this many frames (null: all)
depth_scale: null   # raw depth units per metre; null: cam_params.json's scale, else 6553.5
fx: null            # focal length, pixels; null: cam_params.json, else 600 (NICE-SLAM's camera)
fy: null            # vertical focal length; null: cam_params.json, else 600
cx: null            # principal point x; null: cam_params.json, else 599.5
cy: null            # principal point y; null: cam_params.json, else 339.5
width: null         # width of the images ON DISK that fx..cy are for (calibration, not a resize); null: cam_params.json, else 1200
height: null        # height of the images on disk (calibration, not a resize); null: cam_params.json, else 680
gt_mesh: null       # optional ground-truth mesh file (NICE-SLAM: Replica/<scene>_mesh.ply)
strict: false       # true: no cam_params.json (scene folder or its parent) and not all of fx fy cx cy width height is an error, not a warning + NICE-SLAM's camera
