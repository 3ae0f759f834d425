# The CARLA towns cut into scenes of half the paper's BEV range on each axis: x in [-26, 26] m, y in [-16, 16] m
# (a quarter of the area; 6.4 / 8.6 / 10.7 lanes per scene in highway / train / validation, against 10.2 / 15.2 /
# 19.7 at the paper's range). The CPU main job (configs/pretrain/carla_tiny.yaml) trains on it; the paper's
# range stays in configs/data/carla.yaml for S / M / L.
# python -m topogpt.data.prepare --config configs/data/carla_half.yaml
# Splits as in carla.yaml: Town10HD validates; `train` (Town01, 02, 03, 07) and `highway` (Town04, 06) train.
# About 17k scenes in under 20 s with 2 workers.
source: carla
output_dir: data/carla_half
splits:
  validation: [carla_Town10HD]
  highway: [carla_Town04, carla_Town06]
default_split: train
scene:
  x_range: [-26.0, 26.0]
  y_range: [-16.0, 16.0]
  max_lanes: 60
  pose_spacing: 3.0
  min_pose_distance: 3.0
num_workers: 2
poses_per_unit: 128
chunk_size: 64
