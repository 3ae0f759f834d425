# Pre-training data-fraction scaling (the paper's data ablation) on the TopoGPT-S settings.
# data_fraction 1.0 parses to the run of configs/pretrain/S.yaml (tests/configs/test_sweeps.py).
#   python scripts/sweep.py configs/sweeps/data_scaling.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/pretrain/base.yaml, configs/pretrain/paper.yaml, configs/pretrain/S.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  data.init_args.data_fraction: {values: [0.1, 0.25, 0.5, 1.0]}
