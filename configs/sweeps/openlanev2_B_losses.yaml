# The paper's Table 4 (what the adapter learns from) on OpenLane-V2 subset B, for GPUs: without flow (the DiT's
# output used directly as X_bev, L_align + L_lane), then with flow: L_align only, L_lane only, both (the full
# adapter); each a fragment of configs/finetune/losses/, from the checkpoint linked at runs/pretrain_paper.ckpt.
#   python scripts/sweep.py configs/sweeps/openlanev2_B_losses.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/finetune/base.yaml, configs/finetune/openlanev2_B.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_paper.ckpt}
  config:
    values:
      - configs/finetune/losses/no_flow.yaml
      - configs/finetune/losses/align_only.yaml
      - configs/finetune/losses/lane_only.yaml
      - configs/finetune/losses/full.yaml
