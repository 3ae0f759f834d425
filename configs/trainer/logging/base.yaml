# The logging of every run: W&B (online under a sweep agent or with W&B credentials, offline otherwise; WANDB_MODE or
# offline: true / false decides outright, topogpt.lightning.loggers.WandbLogger), a CSV log, and the callbacks:
# checkpoints that keep the best val/loss and the last, the learning rate, a progress bar, a host-memory release.
# Not a run file: it is the `trainer` value that configs/pretrain/base.yaml and configs/finetune/base.yaml name; it
# sets only these keys of the run's trainer (configs/experiment/carla_tiny_x4.yaml appends a callback with
# `callbacks+`).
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
