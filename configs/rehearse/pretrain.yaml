# Rehearse a pre-training run on the CPU before launching it for real: the same run files, only their sizes shrunk
# (model widths and depths, batch, steps, loader workers; one CPU process in fp32). Add it after the run's files, and
# any sweep point after it:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/paper.yaml \
#     --config configs/pretrain/S.yaml --config configs/trainer/gpu.yaml --config configs/rehearse/pretrain.yaml
# Two training steps, one validation batch (with its greedy decodes), a checkpoint: a minute at most. The test tier
# tests/rehearsal runs every shipped run file and every sweep point this way (docs/design.md, "Rehearsals").
trainer: trainer.yaml  # one CPU process in fp32, two steps, one validation batch
model:
  init_args:
    config:
      n_layer: 1
      n_embd: 32
      n_head: 2
      intermediate_size: 64
      encoder_channels: [8, 16, 16]
    num_eval_samples: 2
    eval_batch_size: 2
    num_log_images: 1
data:
  init_args:
    batch_size: 2
    num_workers: 0
