# Pre-training data-fraction scaling (the paper's data ablation) on the TopoGPT-S settings.
#   python scripts/sweep.py configs/sweeps/data_scaling.yaml --wandb sweep.yaml
configs: [configs/pretrain/base.yaml, configs/trainer/gpu.yaml, configs/pretrain/paper.yaml, configs/pretrain/S.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  data.init_args.data_fraction: {values: [0.1, 0.25, 0.5, 1.0]}
