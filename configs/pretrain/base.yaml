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
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        monitor: val/loss
        mode: min
        save_last: true
        save_top_k: 1
        filename: "{epoch}-{step}"
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
    - class_path: lightning.pytorch.callbacks.RichProgressBar
    - class_path: topogpt.lightning.memory.ReleaseHostMemory  # long runs hold their memory (docs/results.md)
      init_args:
        every_n_steps: 100
model:
  class_path: topogpt.lightning.pretrain.PretrainModule
data:
  class_path: topogpt.data.batches.datamodule.CarlaDataModule
