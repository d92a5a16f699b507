# Sparse voxel-block backend (uniffield.backends.sparse): 8^3 blocks in a hash, allocated where
# frames see surfaces; memory follows the observed surface and the map grows past grid.dims.
name: sparse
truncation: 3.0        # truncation distance in voxels (metres = truncation * voxel_size)
max_weight: .inf       # per-voxel weight cap; .inf = no cap (Open3D VoxelBlockGrid's behaviour)
depth_min: 0.1         # metres; closer depths are ignored
depth_max: 5.0         # metres; farther depths are ignored
dtype: float32         # storage dtype of the volumes (arithmetic is float32)
block_size: 8          # block edge in voxels
tile: 8                # pixel tile edge used to find a frame's blocks
max_gb: 8.0            # memory budget of the blocks (GB); a frame that would exceed it is refused
segment_blocks: 1024   # the pools grow by segments of this many blocks (about 10 MB at float32)
