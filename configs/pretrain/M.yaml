# TopoGPT-M (45.9 M parameters) pre-training with the paper's settings: 8 GPUs x batch 128,
# 16 epochs, on the mixture of Argoverse 2, nuPlan and Waymo map scenes (prepare each with
# `python -m topogpt.data.prepare --config configs/data/<source>.yaml`).
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/trainer/gpu.yaml --config configs/pretrain/M.yaml
# The model block equals the preset ModelConfig.from_name("topogpt-m") (a test keeps them equal).
trainer:
  max_epochs: 16
  val_check_interval: 0.25
model:
  init_args:
    config:
      name: topogpt-m
      n_layer: 8
      n_embd: 640
      n_head: 10
      intermediate_size: 1728
      encoder_channels: [32, 64, 128, 256]
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0003
        weight_decay: 0.05
        betas: [0.9, 0.95]
    scheduler:
      class_path: topogpt.lightning.pretrain.WarmupCosineLR
      init_args:
        warmup_steps: 2000
    eval_every_n_epochs: 1
    num_eval_samples: 64
data:
  class_path: topogpt.data.datamodule.LaneGraphDataModule
  init_args:
    data_dir: [data/av2, data/nuplan, data/waymo]
    batch_size: 128
    num_workers: 8
    pad_to_max_length: true
