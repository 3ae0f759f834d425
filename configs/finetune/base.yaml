# Common settings of every fine-tuning run (stage 2: cameras -> BEV -> flow adapter -> the pre-trained ALST with
# LoRA). Combine with a variant (later files win) and name the pre-training checkpoint:
#   python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
#     --model.init_args.pretrained <pre-training run>/checkpoints/last.ckpt
# Logs and callbacks as pre-training's: configs/trainer/logging/base.yaml (W&B, offline without credentials, plus
# CSV; checkpoints keep the best val/loss, here the lane cross-entropy given the adapted BEV tokens, and the last).
seed_everything: 0
trainer: ../trainer/logging/base.yaml  # W&B + CSV logs; checkpoints (best val/loss, last), LR, progress, memory
model:
  class_path: topogpt.lightning.finetune.FinetuneModule
  init_args:
    scheme: lora
data:
  class_path: topogpt.data.batches.datamodule.CarlaDataModule
