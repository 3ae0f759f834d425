# Table 4, the full adapter: with flow, L_flow + L_align + L_lane over N_flow unrolled steps (the defaults, spelled
# out). A value of configs/sweeps/finetune_losses.yaml (and the OpenLane-V2 loss sweeps); or add it with --config.
model:
  init_args:
    flow_weight: 1.0
    align_weight: 1.0
    lane_weight: 1.0
