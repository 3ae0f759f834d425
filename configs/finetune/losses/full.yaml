# Table 5, the full adapter: L_flow + L_align + L_lane with N_flow unrolled steps (the defaults, spelled out).
# A value of configs/sweeps/finetune_losses.yaml; or add it to a fine-tuning run with --config.
model:
  init_args:
    flow_weight: 1.0
    align_weight: 1.0
    lane_weight: 1.0
