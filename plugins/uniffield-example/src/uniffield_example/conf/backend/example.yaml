# Key-frame dense TSDF fusion (plugin uniffield-example).
name: example
min_translation: 0.05   # metres the camera must move since the last key frame ...
min_rotation_deg: 5.0   # ... or degrees it must turn
truncation: 3.0         # voxels
depth_max: 5.0          # metres
