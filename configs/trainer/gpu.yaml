# Trainer fragment for the paper's GPU runs (8 GPUs, DDP, bf16 mixed precision). Add it after a run config:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/paper.yaml \
#     --config configs/pretrain/S.yaml --config configs/trainer/gpu.yaml
# More nodes: --trainer.num_nodes N, one launch per node (torchrun or SLURM, as Lightning documents).
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: bf16-mixed
  gradient_clip_val: 1.0
