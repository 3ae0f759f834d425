# The paper's Table 5 (Euler steps of the flow adapter, train = inference) on the CPU fine-tuning main job:
# N_flow in {0, 3, 6, 9}, from the checkpoint linked at runs/pretrain_main.ckpt.
#   python scripts/sweep.py configs/sweeps/finetune_steps.yaml [--run | --wandb sweep.yaml]
configs: [configs/finetune/base.yaml, configs/finetune/carla_tiny.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_main.ckpt}
  model.init_args.adapter.steps: {values: [0, 3, 6, 9]}
