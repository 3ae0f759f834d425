# Four times the main job's steps (12,000, cosine schedule stretched to match), checkpoints every 3,000 steps:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \
#     --config configs/trainer/carla_tiny_x4.yaml
# 90 min 42 s on the 2-core Xeon (cqmnizr9). Greedy M-R on 200 Town10HD scenes, full / half raster, at steps 3,000,
# 6,000, 9,000 and 12,000: 22.0 / 23.3, 28.7 / 28.0, 31.7 / 30.5 and 35.5 / 33.2 % (README "What the main job
# reaches"); the 3,200-step main job reaches 23.4 / 23.4 %.
trainer:
  max_time: "00:01:35:00"
  max_steps: 12000
  val_check_interval: 3000
  callbacks+:  # appended to base.yaml's callbacks
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        every_n_train_steps: 3000
        save_top_k: -1
        filename: "anytime-{step}"
model:
  init_args:
    scheduler:
      init_args:
        max_steps: 12000
