# MC dropout (uniffield.uncertainty.sampling.McDropout): T refinements with only the refiner's
# dropout layers on; outputs their mean, uncertainties the log of their variance (+ aleatoric).
# Training with it trains the heteroscedastic loss (p), with the refiner's dropout.
name: mc_dropout
samples: 10              # T passes
include_aleatoric: true  # add the passes' mean predicted variance (total = epistemic + aleatoric)
seed: 0                  # pass t draws its dropout masks from seed + t
cache: true              # keep the T volumes while the field is unchanged (T x V_psi memory)
p: 0.5                   # the heteroscedastic loss's p when training
