# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: null
  logger: false
  callbacks: []
  fast_dev_run: false
  max_epochs: 100
  min_epochs: null
  max_steps: 900
  min_steps: null
  max_time: 00:00:28:00
  limit_train_batches: null
  limit_val_batches: 2
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: 300
  check_val_every_n_epoch: null
  num_sanity_val_steps: null
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: false
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: topogpt.lightning.finetune.FinetuneModule
  init_args:
    pretrained: runs/topogpt/uyhbjq95/checkpoints/last.ckpt
    scheme: lora
    preset: null
    config: null
    point_heads: null
    bev_encoder:
      depth: 18
      weights: null
      channels: 64
      cells: null
      z_range:
      - -1.5
      - 1.0
      z_bins: 4
      checkpoint: false
    adapter:
      depth: 2
      heads: 4
      mlp_ratio: 4.0
      steps: 6
      time_sampling: logit_normal
      checkpoint: false
    lora:
      rank: 8
      alpha: 16.0
      dropout: 0.0
      target_modules:
      - attn.qkv
      - attn.proj
      - mlp.fc_1
      - mlp.fc_2
      - mlp.proj
    height:
      mode: constant
      value: -0.33
      weight: 1.0
    flow_weight: 1.0
    align_weight: 1.0
    lane_weight: 1.0
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.001
        betas:
        - 0.9
        - 0.999
        eps: 1.0e-08
        weight_decay: 0.01
        amsgrad: false
        maximize: false
        foreach: null
        capturable: false
        differentiable: false
        fused: null
    scheduler:
      class_path: topogpt.lightning.WarmupCosineLR
      init_args:
        warmup_steps: 50
        max_steps: null
        min_lr_ratio: 0.1
        last_epoch: -1
    eval_every_n_epochs: 1
    num_eval_samples: 4
    eval_batch_size: 16
    num_log_images: 4
    point_metrics: true
    decode_order_tol: null
    decode_distinct_radius: null
data:
  class_path: topogpt.data.datamodule.CarlaDataModule
  init_args:
    data_dir: data/carla_half
    prepare_config: configs/prepare/carla.yaml
    train_split:
    - train
    - highway
    weights:
    - 0.8
    - 0.2
    val_split: validation
    batch_size: 4
    num_workers: 1
    bev:
      x_range:
      - -26.0
      - 26.0
      y_range:
      - -16.0
      - 16.0
      raster_size:
      - 80
      - 128
      n_bins_x: 64
      n_bins_y: 64
    tokenizer:
      max_lanes: 60
      point_order: ends_first
    augment:
      p_mirror: 0.5
      max_rotation: 0.2617993877991494
      max_translation:
      - 4.0
      - 2.0
    degradation: null
    data_fraction: 1.0
    pad_to_max_length: false
    val_subset: null
    seed: 0
    sensors:
      rig: openlanev2_A
      scale: 0.0625
      jitter: true
      pad_to: 16
      crop_front: true
      render:
        x_range:
        - -52.0
        - 52.0
        y_range:
        - -32.0
        - 32.0
        res: 0.125
        lane_width: 3.6
        mark_width: 0.15
        dash:
        - 3.0
        - 6.0
        stop_line_width: 0.4
        step: 1.0
        vehicles:
        - 0
        - 8
        ego_clearance: 6.0
        brightness: 0.25
        exposure: 0.1
        white_balance: 0.06
        noise: 8.0
optimizer: null
lr_scheduler: null
