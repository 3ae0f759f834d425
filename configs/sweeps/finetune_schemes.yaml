# The paper's Table 3 (fine-tuning schemes) on the CPU fine-tuning main job: from scratch, the pre-trained ALST
# frozen, with LoRA (the default), fully fine-tuned; every run from the pre-training main job's checkpoint, linked
# at runs/pretrain_main.ckpt (scripts/whole_path.sh links it; or `ln -s <run>/checkpoints/last.ckpt runs/pretrain_main.ckpt`).
#   python scripts/sweep.py configs/sweeps/finetune_schemes.yaml [--run | --wandb sweep.yaml]
configs: [configs/finetune/base.yaml, configs/finetune/carla_tiny.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_main.ckpt}
  model.init_args.scheme: {values: [scratch, freeze, lora, full]}
