# Model-size scaling: TopoGPT-S / M / L (24.7 M / 45.9 M / 91.3 M parameters in the paper) with the paper's recipe.
#   python scripts/sweep.py configs/sweeps/model_size.yaml --wandb sweep.yaml
configs: [configs/pretrain/base.yaml, configs/trainer/gpu.yaml, configs/pretrain/paper.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  model.init_args.preset: {values: [topogpt-s, topogpt-m, topogpt-l]}
