# Model-size scaling: TopoGPT-S / M / L (24.7 M / 45.9 M / 91.3 M parameters in the paper) with the paper's recipe.
# Each point parses to the run of configs/pretrain/S.yaml, M.yaml or L.yaml (tests/configs/test_sweeps.py).
#   python scripts/sweep.py configs/sweeps/model_size.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/pretrain/base.yaml, configs/pretrain/paper.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  model.init_args.preset: {values: [topogpt-s, topogpt-m, topogpt-l]}
