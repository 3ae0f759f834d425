# Rehearse a fine-tuning run on the CPU before launching it for real: the same run files, only their sizes shrunk
# (a ResNet-18 without pre-trained weights, narrow fusion and lift, a one-block DiT, LoRA rank 2, batch, steps, loader
# workers; one CPU process in fp32). The pre-trained model's own sizes come from its checkpoint (rehearse its
# pre-training with configs/rehearse/pretrain.yaml). Add it after the run's files, and any sweep point after it:
#   python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/openlanev2_A.yaml \
#     --config configs/trainer/gpu.yaml --config configs/rehearse/finetune.yaml \
#     --model.init_args.pretrained <a rehearsed pre-training run>/checkpoints/last.ckpt
# Images keep the data's scale: rehearse on a small export (python -m topogpt.data.openlanev2.export ... --limit 16).
trainer: trainer.yaml  # one CPU process in fp32, two steps, one validation batch
model:
  init_args:
    bev_encoder:
      depth: 18
      weights: null
      channels: 16
      z_bins: 2
    adapter:
      depth: 1
      heads: 2
    lora:
      rank: 2
      alpha: 4.0
    num_eval_samples: 2
    eval_batch_size: 2
    num_log_images: 1
data:
  init_args:
    batch_size: 2
    num_workers: 0
