# Lightning Trainer, data-parallel over all GPUs of a node.
accelerator: gpu
devices: -1
strategy: ddp
precision: 16-mixed
sync_batchnorm: true
max_steps: 100000
log_every_n_steps: 50
