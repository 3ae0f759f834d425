# Smallest fine-tuning run (CPU, seconds), from a checkpoint of configs/debug/tiny.yaml: what the integration tests
# and new contributors use. Subset B's six cameras at 1/32 scale, a narrow ResNet-18, two Euler steps, LoRA rank 2:
#   python cli.py fit --config configs/finetune/base.yaml --config configs/debug/finetune_tiny.yaml \
#     --model.init_args.pretrained <a configs/debug/tiny.yaml run>/checkpoints/last.ckpt
trainer:
  accelerator: cpu
  devices: 1
  fast_dev_run: 2
  logger: false
  callbacks: []
  enable_progress_bar: false
  default_root_dir: runs/debug
model:
  init_args:
    bev_encoder:
      depth: 18
      channels: 16
      z_bins: 2
    adapter:
      depth: 1
      heads: 2
      steps: 2
    lora:
      rank: 2
      alpha: 4.0
    num_eval_samples: 2
    eval_batch_size: 2
    num_log_images: 1
data:
  init_args:
    batch_size: 2
    num_workers: 0
    val_subset: 4
    degradation: null
    tokenizer:
      max_lanes: 60
    sensors:
      rig: openlanev2_B
      scale: 0.03125
      render:
        vehicles: [0, 0]
