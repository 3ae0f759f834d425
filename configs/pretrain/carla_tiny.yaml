# The main job: pre-train a small TopoGPT prior on the CARLA towns on 2 CPU cores in under 30 minutes.
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# Prepares data/carla_half on first use, trains with global augmentation and condition degradation, validates every
# 800 steps on 320 Town10HD scenes (held out) and greedy-decodes 16 of them (val/M-P, val/M-R, val/M-T; images under
# runs/csv/version_*/samples). bf16 autocast where the CPU has native bf16 kernels (AMX / AVX512-BF16); elsewhere
# the CLI falls back to fp32 with a warning. Results: docs/results.md.
model: ../model/carla_tiny.yaml
data: ../data/carla_half.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: bf16-mixed
  max_time: "00:00:28:00"  # a guard: on a slower machine the run stops here, wherever it got
  max_epochs: 100
  max_steps: 3200
  val_check_interval: 800
  check_val_every_n_epoch: null
  limit_val_batches: 20  # 320 Town10HD scenes
