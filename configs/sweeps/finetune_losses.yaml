# The paper's Table 4 (what the adapter learns from) on the CPU fine-tuning main job: the full adapter (flow +
# L_align + L_lane), without flow (N_flow = 0: BEV tokens straight into ALST), L_align only, L_lane only; each a
# fragment of configs/finetune/losses/, from the checkpoint linked at runs/pretrain_main.ckpt.
#   python scripts/sweep.py configs/sweeps/finetune_losses.yaml [--run | --wandb sweep.yaml]
configs: [configs/finetune/base.yaml, configs/finetune/carla_tiny.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_main.ckpt}
  config:
    values:
      - configs/finetune/losses/full.yaml
      - configs/finetune/losses/no_flow.yaml
      - configs/finetune/losses/align_only.yaml
      - configs/finetune/losses/lane_only.yaml
