# Model-size scaling: TopoGPT-S / M / L (24.7 M / 45.9 M / 91.3 M parameters), later --config wins.
#   python scripts/sweep.py configs/sweeps/model_size.yaml --wandb sweep.yaml
configs: [configs/pretrain/base.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  config: {values: [configs/pretrain/S.yaml, configs/pretrain/M.yaml, configs/pretrain/L.yaml]}
