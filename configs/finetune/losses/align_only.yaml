# Table 5, L_align only: the adapter learns to reproduce the scene tokens (with L_flow); no lane loss, so LoRA
# stays at zero. A value of configs/sweeps/finetune_losses.yaml; or add it to a fine-tuning run with --config.
model:
  init_args:
    lane_weight: 0.0
