# Uncertainty from the input indicators alone (uniffield.uncertainty.baselines.IndicatorOnly):
# log(s^2 + s0^2) - log(1 + n) of the back-projection's count n and feature variance s^2; no
# learned head. The baseline that shows what the network adds.
name: indicator_only
p: 0.5                   # the heteroscedastic loss's p when training
