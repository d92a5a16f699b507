# Dense torch volume backend with classical TSDF + colour fusion (uniffield.backends.dense).
name: dense
truncation: 3.0        # truncation distance in voxels (metres = truncation * voxel_size)
max_weight: .inf       # per-voxel weight cap; .inf = no cap (Open3D VoxelBlockGrid's behaviour)
depth_min: 0.1         # metres; closer depths are ignored
depth_max: 5.0         # metres; farther depths are ignored (pass the same depth_max to Open3D)
dtype: float32         # storage dtype of the volumes (arithmetic is float32)
culling: true          # true: only 8^3 blocks near surfaces (fast); false: exact, every voxel
block_size: 8          # block edge in voxels for the culled path
tile: 8                # pixel tile edge used to find the active blocks
