# Trainer fragment for CPU runs (this machine, CI-sized jobs). Combine with a run config:
#   python cli.py fit --config configs/pretrain/carla_tiny.yaml --config configs/trainer/cpu.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
