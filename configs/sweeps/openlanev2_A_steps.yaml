# The paper's Table 5 (Euler steps of the flow adapter, the same in training and inference) on OpenLane-V2 subset A,
# for GPUs: N_flow in {0, 3, 6, 9} (0: the DiT's output used directly, Table 4's "w/o flow"), from the checkpoint
# linked at runs/pretrain_paper.ckpt.
#   python scripts/sweep.py configs/sweeps/openlanev2_A_steps.yaml --wandb sweep.yaml && wandb sweep sweep.yaml
configs: [configs/finetune/base.yaml, configs/finetune/openlanev2_A.yaml, configs/trainer/gpu.yaml]
method: grid
metric: {name: val/M-R, goal: maximize}
parameters:
  model.init_args.pretrained: {value: runs/pretrain_paper.ckpt}
  model.init_args.adapter.steps: {values: [0, 3, 6, 9]}
