# The paper's Table 3 (fine-tuning schemes) on OpenLane-V2 subset B (six nuScenes cameras), for GPUs: from scratch, the
# pre-trained ALST frozen, with LoRA (the default), fully fine-tuned. Every run starts from the paper's pre-training
# checkpoint, linked at runs/pretrain_paper.ckpt: `ln -s <paper pre-training>/checkpoints/last.ckpt runs/pretrain_paper.ckpt`.
#   python scripts/sweep.py configs/sweeps/openlanev2_B_schemes.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/finetune/base.yaml, configs/finetune/openlanev2_B.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_paper.ckpt}
  model.init_args.scheme: {values: [scratch, freeze, lora, full]}
