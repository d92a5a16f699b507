# Three MLP decoders (rgb, semantic feature, TSDF), each with a log-variance head
# (uniffield.networks.heads.FieldHeads). in_dim (V_psi's channels) and feature_dim (the
# teacher's dim; 0 disables the feature head) are set at run time by the model.
name: mlp
hidden: 64                  # width of each head's trunk
layers: 2                   # Linear-activation layers per trunk
activation: relu            # relu | gelu | silu | softplus | leaky_relu
feature_output: none        # none | normalize (L2-normalised semantic features)
logvar_range: [-10.0, 10.0] # soft clamp of every log-variance
weights: null               # optional local state-dict file (torch.save(model.state_dict()))
