# The paper's pre-training ablation (G.A. = global augmentation, C.D. = condition degradation), 2 x 2 at the paper's
# scale: TopoGPT-S on the AV2 + nuPlan + Waymo mixture with the paper's recipe (configs/pretrain/S.yaml); "{}" = the
# default GlobalAugment / ConditionDegradation, null = off. configs/sweeps/pretrain_ablations.yaml is the same grid
# on the CPU main job.
#   python scripts/sweep.py configs/sweeps/paper_ablations.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/pretrain/base.yaml, configs/pretrain/paper.yaml, configs/pretrain/S.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  data.init_args.augment: {values: ["{}", "null"]}
  data.init_args.degradation: {values: ["{}", "null"]}
