# Table 5, without flow: N_flow = 0, the BEV tokens go straight into ALST (L_align on them, L_lane through them).
# A value of configs/sweeps/finetune_losses.yaml; or add it to a fine-tuning run with --config.
model:
  init_args:
    adapter:
      steps: 0
