# Smallest end-to-end run (CPU, seconds): what the integration test and new contributors use.
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/debug/tiny.yaml
trainer:
  accelerator: cpu
  devices: 1
  fast_dev_run: 2
  logger: false
  callbacks: []
  enable_progress_bar: false
  default_root_dir: runs/debug
model:
  class_path: topogpt.lightning.pretrain.PretrainModule
  init_args:
    preset: topogpt-debug
    num_eval_samples: 2
    eval_batch_size: 2
data:
  init_args:
    batch_size: 4
    num_workers: 0
    val_subset: 8
    tokenizer:
      max_lanes: 60
