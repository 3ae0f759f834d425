# The CPU main job's model: the topogpt-tiny preset made deeper and wider, a stride-8 scene encoder, and the
# point heads (ALSTWithPointHeads) with the auxiliary endpoint loss. configs/pretrain/carla_tiny.yaml uses it:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# What each setting bought is measured in docs/results.md.
class_path: topogpt.lightning.pretrain.PretrainModule
init_args:
  preset: topogpt-tiny
  config:
    name: carla-tiny
    n_layer: 4
    n_embd: 128
    n_head: 4
    encoder_channels: [32, 64, 128]  # stride 8: 10 x 16 scene tokens on the half-range raster
  point_heads:
    pointer_dim: 32
  optimizer:
    class_path: torch.optim.AdamW
    init_args:
      lr: 0.001
      weight_decay: 0.05
  scheduler:
    class_path: topogpt.lightning.schedule.WarmupCosineLR
    init_args:
      warmup_steps: 300  # the cosine ends at trainer.max_steps
  endpoint_loss_weight: 0.5  # start / end heat maps on the pointer cells
  point_label_sigma: 0.75  # Gaussian point targets over neighbouring cells, metres; val/loss stays one-hot
  decode_distinct_radius: 0  # greedy decoding never repeats a lane's start and end cells
  decode_snap_radius: 2  # a start or end within 2 bins of an endpoint already emitted is snapped onto it (our option)
  eval_every_n_epochs: 1
  num_eval_samples: 16
