# The second CPU main job: fine-tune the pre-training main job's prior on rendered cameras of the CARLA towns (subset
# A's seven cameras at 1/16 scale, ResNet-18, LoRA on ALST) on 2 CPU cores in under 30 minutes; Town10HD validates.
#   python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
#     --model.init_args.pretrained <pre-training main job>/checkpoints/last.ckpt
# Then predict the held-out town's exported frames and score them: configs/finetune/predict_carla_A.yaml.
# Results (LoRA against training from scratch, the paper's Table 3 at CPU scale): docs/results.md.
model:
  init_args:
    scheme: lora
    bev_encoder:
      depth: 18
      channels: 64
      z_range: [-1.5, 1.0]
      z_bins: 4
    adapter:
      depth: 2
      heads: 4
      steps: 6
    lora:
      rank: 8
      alpha: 16.0
    height:
      mode: constant
      value: -0.33  # subset A's road in the ego frame (the rendered rig's too)
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.001
        weight_decay: 0.01
    scheduler:
      class_path: topogpt.lightning.schedule.WarmupCosineLR
      init_args:
        warmup_steps: 50
    num_eval_samples: 16
    eval_batch_size: 16
    decode_snap_radius: 2  # as the pre-training main job: endpoints within 2 bins of an emitted one snap onto it
data: ../data/carla_half_cameras.yaml
trainer:
  accelerator: cpu
  devices: 1
  precision: bf16-mixed  # as the pre-training main job: 1.43x a fp32 step where the CPU has native bf16; else fp32
  max_time: "00:00:28:00"
  max_epochs: 100
  max_steps: 900
  val_check_interval: 300
  check_val_every_n_epoch: null
  limit_val_batches: 10
