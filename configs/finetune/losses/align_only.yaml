# Table 4, with flow, L_align only: flow matching (L_flow) and the alignment of X_bev with the scene tokens; no lane
# loss, so nothing reaches ALST and its LoRA stays frozen (no parameter without a gradient under DDP).
# A value of configs/sweeps/finetune_losses.yaml (and the OpenLane-V2 loss sweeps); or add it to a run with --config.
model:
  init_args:
    lane_weight: 0.0
