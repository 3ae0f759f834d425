# Table 4, with flow, L_lane only: flow matching (L_flow, the unrolled Euler steps) and the lane cross-entropy through
# them; no alignment loss on X_bev. A value of configs/sweeps/finetune_losses.yaml (and the OpenLane-V2 loss sweeps).
model:
  init_args:
    align_weight: 0.0
