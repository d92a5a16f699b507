# Deep ensemble (uniffield.uncertainty.sampling.Ensemble): the field's model and the members,
# each with its own field; outputs their mean, uncertainties the log of their variance
# (+ aleatoric). The shipped members: checkpoints/ensemble/README.md.
name: ensemble
members: [ensemble_1, ensemble_2]  # other checkpoints (paths or shipped names)
include_self: true       # the field's own model (model.checkpoint) is a member
include_aleatoric: true  # add the members' mean predicted variance
p: 0.5                   # the heteroscedastic loss's p when training
