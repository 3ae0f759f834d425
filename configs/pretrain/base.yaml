# Common settings of every pre-training run. Combine with a variant (later files win):
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# Loggers: W&B, online under a sweep agent or with W&B credentials (WANDB_API_KEY, `wandb login`), offline
# otherwise (sync later with `wandb sync runs/wandb/offline-run-*`); WANDB_MODE or offline: true / false decides
# outright (the rule: topogpt.lightning.loggers.WandbLogger). Plus a CSV log; swap in
# lightning.pytorch.loggers.TensorBoardLogger if you prefer.
seed_everything: 0
trainer:
  log_every_n_steps: 10
  logger:
    - class_path: topogpt.lightning.loggers.WandbLogger
      init_args:
        project: topogpt
        save_dir: runs
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: csv
  callbacks: ../trainer/callbacks/base.yaml  # checkpoints (best val/loss, last), LR, progress, memory
model:
  class_path: topogpt.lightning.pretrain.PretrainModule
data:
  class_path: topogpt.data.batches.datamodule.CarlaDataModule
