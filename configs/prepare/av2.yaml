# Pre-training scenes from Argoverse 2 map archives (your own copy of AV2 Motion Forecasting / Sensor).
# python -m topogpt.data.prepare --config configs/prepare/av2.yaml --paths '["/data/av2/train/*/log_map_archive_*.json"]'
# One map per log; poses are sampled along the centerlines (the archives cover each log's surroundings).
# Splits go by log id: list validation logs (fnmatch patterns) under splits.validation.
source: av2
paths: []
output_dir: data/av2
splits:
  validation: []
default_split: train
scene:
  pose_spacing: 10.0
  min_pose_distance: 10.0
num_workers: 8
poses_per_unit: 256
chunk_size: 64
