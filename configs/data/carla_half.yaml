# The CPU main job's data: the CARLA towns cut to half the paper's BEV box on each axis (x +-26 m, y +-16 m, a
# 128 x 80 px raster), prepared into data/carla_half on first use (Town10HD validates). The main job
# (configs/pretrain/carla_tiny.yaml) uses it; any other run trains on it with --data configs/data/carla_half.yaml.
class_path: topogpt.data.batches.datamodule.CarlaDataModule
init_args:
  data_dir: data/carla_half
  bev: bev/carla_half.yaml  # the half box
  tokenizer: tokenizer/carla_half.yaml  # the main job's tokenizer: 60 lanes, ends first
  weights: [0.8, 0.2]  # draw the junction towns (train) 4 : 1 against the highway towns (highway)
  batch_size: 16
  num_workers: 1
