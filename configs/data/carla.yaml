# The CARLA towns at the paper's BEV box (x +-52 m, y +-32 m, 256 x 160 px), prepared into data/carla on first use.
# Add it to any run to pre-train on CARLA instead of the run's own data, e.g.
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/paper.yaml \
#     --config configs/pretrain/S.yaml --data configs/data/carla.yaml
class_path: topogpt.data.batches.datamodule.CarlaDataModule
init_args:
  data_dir: data/carla
  weights: [0.8, 0.2]  # junction towns (train) 4 : 1 against the highway towns (highway)
