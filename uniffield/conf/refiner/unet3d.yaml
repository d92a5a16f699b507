# A 3D U-Net refining [V_c, V_d, V_u] into the unified feature volume V_psi
# (uniffield.networks.unet3d.UNet3D). in_channels is not a key here: the model sets it at run
# time from the channels of the input volumes.
name: unet3d
out_channels: 16      # unified feature dim of V_psi (the heads' in_dim)
base_channels: 16     # channels at full resolution, doubled per level (8-16 on a CPU)
depth: 2              # stride-2 down-sampling levels; receptive radius 23 voxels at depth 2
dropout: 0.0          # Dropout3d after every stage; > 0 for MC dropout
norm: batch           # batch | instance | group | none (batch/none keep outputs local)
upsample: trilinear   # trilinear | transpose
weights: null         # optional local state-dict file (torch.save(model.state_dict()))
