# The two options that most raised the CPU main job's lane recall, 2 x 2 on the main-job settings: the scene
# encoder's stride (encoder_channels: 4 stages = stride 16, 5 x 8 scene tokens of 6.5 m; 3 stages = stride 8,
# 10 x 16 tokens of 3.25 m) and the auxiliary endpoint loss on the pointer cells (PretrainModule
# endpoint_loss_weight; 0 = the paper's loss). Results: docs/results.md.
#   python scripts/sweep.py configs/sweeps/cpu_prior.yaml [--run | --wandb sweep.yaml]
configs: [configs/pretrain/base.yaml, configs/pretrain/carla_tiny.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  model.init_args.config.encoder_channels:
    values: ["[16, 32, 64, 128]", "[32, 64, 128]"]
  model.init_args.endpoint_loss_weight:
    values: [0.0, 0.5]
