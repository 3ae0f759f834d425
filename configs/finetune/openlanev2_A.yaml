# The paper's fine-tuning on OpenLane-V2 subset A (seven Argoverse 2 cameras), for GPUs: ResNet-50 from ImageNet,
# the BEV lift at the paper's box, N_flow = 6, LoRA on ALST, 24 epochs, 8 GPUs x batch 8 (configs/trainer/gpu.yaml).
# Name a checkpoint of the paper's pre-training (configs/pretrain/paper.yaml with S / M / L: the same box and
# tokenizer as this data):
#   python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/openlanev2_A.yaml \
#     --config configs/trainer/gpu.yaml --model.init_args.pretrained <paper pre-training>/checkpoints/last.ckpt
# Then predict the validation split into a submission and score it (the fine-tuned checkpoint holds every weight):
#   python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/openlanev2_A.yaml \
#     --config configs/finetune/submission.yaml --ckpt_path <fine-tuning run>/checkpoints/last.ckpt
#   python -m topogpt.evaluate --gt data/OpenLane-V2/data_dict_subset_A_val.pkl --pred runs/submission.pkl
# Tables 3-5: configs/sweeps/openlanev2_A_{schemes,losses,steps}.yaml. Rehearse on the CPU first:
# configs/rehearse/finetune.yaml (tests/rehearsal runs this file that way).
model:
  class_path: topogpt.lightning.finetune.FinetuneModule  # base.yaml's, restated: openlanev2_B.yaml includes this file
  init_args:
    scheme: lora
    bev_encoder:
      depth: 50
      weights: IMAGENET1K_V1  # torchvision's; or a local state-dict file where there is no internet
      channels: 128
      z_range: [-3.0, 2.0]
      z_bins: 8
      checkpoint: true
    adapter:
      depth: 4
      heads: 8
      steps: 6
    lora:
      rank: 16
      alpha: 32.0
    height:
      mode: head  # subset A's cities are hilly: z from the BEV features, trained on the GT lanes' z
      value: -0.33
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.0002
        weight_decay: 0.01
    scheduler:
      class_path: topogpt.lightning.schedule.WarmupCosineLR
      init_args:
        warmup_steps: 500
    num_eval_samples: 256
    eval_batch_size: 32
data:
  class_path: topogpt.data.openlanev2.datamodule.OpenLaneV2DataModule
  init_args:
    root: data/OpenLane-V2
    subset: A
    image_scale: 0.5  # TopoNet's
    degradation: null  # a pre-training setting: fine-tuning reads the GT raster, never the degraded condition
    batch_size: 8
    num_workers: 8
trainer:
  max_epochs: 24
  precision: bf16-mixed
  check_val_every_n_epoch: 2
