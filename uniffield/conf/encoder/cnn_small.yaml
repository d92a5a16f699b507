# A small, fast strided CNN (uniffield.encoders.cnn.CNNSmall).
name: cnn_small
out_channels: 16   # feature channels C
stride: 4          # output stride (power of two)
width: 16          # channels of the first stage
weights: null      # optional local state-dict file (torch.save(model.state_dict()))
