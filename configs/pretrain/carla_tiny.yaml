# The main job: pre-train a small TopoGPT prior on the CARLA towns on 2 CPU cores in <= 30 minutes.
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# Prepares data/carla on first use (Town10HD held out for validation), then trains with global
# augmentation and condition degradation; validates every 250 steps on 320 Town10HD scenes and
# greedy-decodes 16 of them (val/M-P, val/M-R, val/M-T; images under runs/csv/version_*/samples).
trainer:
  accelerator: cpu
  devices: 1
  max_time: "00:00:28:00"
  max_epochs: 100
  max_steps: 1800
  val_check_interval: 250
  check_val_every_n_epoch: null
  limit_val_batches: 10
model:
  init_args:
    config:
      name: carla-tiny
      n_layer: 4
      n_embd: 128
      n_head: 4
      encoder_channels: [16, 32, 64, 64, 128]  # stride 32: a 5 x 8 scene-token grid, fast on a CPU
      # Shared per-column / per-row terms on the point tokens' embedding and logits: with them the
      # tiny prior learns to read its raster within minutes. Single random lanes, 300 steps at lr 1e-3,
      # validation loss with the true raster vs another scene's: 3.55 vs 5.80 with them, 5.28 vs 5.65
      # without, no gap at all with CoordConv (encoder_coords), nor for the plain model at lr 3e-3
      # (python benchmarks/probe_conditioning.py synthetic --help).
      point_axis_embedding: true
      point_axis_head: true
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.001
        weight_decay: 0.05
    scheduler:
      class_path: topogpt.lightning.pretrain.WarmupCosineLR
      init_args:
        warmup_steps: 100
        max_steps: 1800
    eval_every_n_epochs: 1
    num_eval_samples: 16
data:
  init_args:
    batch_size: 32
    num_workers: 1
