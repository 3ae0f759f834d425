# Table 5, L_lane only: the lane cross-entropy through the unrolled steps, no flow or alignment loss.
# A value of configs/sweeps/finetune_losses.yaml; or add it to a fine-tuning run with --config.
model:
  init_args:
    flow_weight: 0.0
    align_weight: 0.0
