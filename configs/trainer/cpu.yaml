# Trainer fragment for CPU runs in fp32 (CI-sized jobs, CPUs without native bf16). Add it after a run config:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \
#     --config configs/trainer/cpu.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
