# Uniform noise as every uncertainty (uniffield.uncertainty.baselines.RandomUncertainty): the
# lower reference.
name: random
seed: 0
p: 0.5                   # the heteroscedastic loss's p when training
