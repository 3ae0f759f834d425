# Trainer fragment for the paper's GPU runs (8 GPUs, DDP, bf16 mixed precision).
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: bf16-mixed
  gradient_clip_val: 1.0
