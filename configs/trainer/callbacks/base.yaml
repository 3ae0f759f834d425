# The callbacks of every run: checkpoints that keep the best val/loss and the last, the learning rate, a progress
# bar, and a host-memory release. Not a run file: it is the `trainer.callbacks` value that configs/pretrain/base.yaml
# and configs/finetune/base.yaml name (configs/experiment/carla_tiny_x4.yaml appends one with `callbacks+`).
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
