# Heteroscedastic loss 0.5*exp(-u)*L + 0.5*u, blended per sample with the plain loss L by a
# Bernoulli(p) mask (uniffield.uncertainty.heteroscedastic.Heteroscedastic).
name: heteroscedastic
p: 0.5             # probability of the heteroscedastic loss per sample (1: always, 0: plain)
reduction: mean    # mean, sum or none
seed: null         # seed of the Bernoulli masks; null uses torch's global generator
