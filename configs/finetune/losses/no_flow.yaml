# Table 4, without flow (= Table 5's N_flow = 0): no flow matching; the DiT runs once on the BEV tokens and its output
# is X_bev itself, aligned with the scene tokens (L_align) and fed to ALST (L_lane); no path, so no L_flow.
# A value of configs/sweeps/finetune_losses.yaml (and the OpenLane-V2 loss sweeps); or add it to a run with --config.
model:
  init_args:
    adapter:
      steps: 0
