# Lightning Trainer, data-parallel over 2 CPU processes (tests of the DDP path).
accelerator: cpu
devices: 2
strategy: ddp_spawn
precision: 32-true
max_steps: 1000
log_every_n_steps: 10
