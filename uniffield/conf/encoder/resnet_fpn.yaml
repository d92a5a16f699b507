# A small ResNet (basic blocks) with an FPN top-down pathway, as in Atlas
# (uniffield.encoders.fpn.ResNetFPN; no torchvision needed).
name: resnet_fpn
out_channels: 32    # feature channels C
stride: 4           # output stride: 2, 4, ..., 2**(len(layers)+1)
layers: [2, 2, 2]   # basic blocks per stage (each stage halves the resolution)
width: 32           # channels of the stem and first stage (doubling per stage, capped at 8x)
fpn_channels: null  # top-down pathway channels (null: out_channels)
weights: null       # optional local state-dict file (torch.save(model.state_dict()))
