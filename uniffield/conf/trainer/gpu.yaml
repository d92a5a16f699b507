# Lightning Trainer on one GPU.
accelerator: gpu
devices: 1
precision: 16-mixed
max_steps: 100000
log_every_n_steps: 50
