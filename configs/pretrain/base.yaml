# Common settings of every pre-training run. Combine with a variant (later files win):
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# Logs and callbacks: configs/trainer/logging/base.yaml (W&B, offline without credentials: sync later with
# `wandb sync runs/wandb/offline-run-*`; a CSV log; checkpoints of the best val/loss and the last).
seed_everything: 0
trainer: ../trainer/logging/base.yaml  # W&B + CSV logs; checkpoints (best val/loss, last), LR, progress, memory
model:
  class_path: topogpt.lightning.pretrain.PretrainModule
data:
  class_path: topogpt.data.batches.datamodule.CarlaDataModule
