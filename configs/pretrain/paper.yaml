# The paper's pre-training recipe: 16 epochs, AdamW, warm-up + cosine, on the AV2 + nuPlan + Waymo mixture
# (configs/data/mixture.yaml), 8 GPUs x batch 128. Name the model size with S.yaml, M.yaml or L.yaml:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/paper.yaml \
#     --config configs/pretrain/S.yaml --config configs/trainer/gpu.yaml
trainer:
  max_epochs: 16
  val_check_interval: 0.25
model:
  init_args:
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0003
        weight_decay: 0.05
        betas: [0.9, 0.95]
    scheduler:
      class_path: topogpt.lightning.schedule.WarmupCosineLR
      init_args:
        warmup_steps: 2000
    eval_every_n_epochs: 1
    num_eval_samples: 64
data: ../data/mixture.yaml
