# The main job trained longer: 12,000 steps (3.75 times its 3,200; the cosine schedule follows max_steps), with a
# validation and a checkpoint every 3,000 steps: the curve of docs/results.md "12,000 steps".
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \
#     --config configs/experiment/carla_tiny_x4.yaml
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
