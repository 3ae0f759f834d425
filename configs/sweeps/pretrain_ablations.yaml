# The paper's pre-training ablation (G.A. = global augmentation, C.D. = condition degradation), 2 x 2 on the CPU main
# job: "{}" = the default GlobalAugment / ConditionDegradation (what carla_tiny.yaml trains with), null = off.
#   python scripts/sweep.py configs/sweeps/pretrain_ablations.yaml [--run | --wandb sweep.yaml]
configs: [configs/pretrain/base.yaml, configs/pretrain/carla_tiny.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  data.init_args.augment: {values: ["{}", "null"]}
  data.init_args.degradation: {values: ["{}", "null"]}
