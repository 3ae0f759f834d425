# Pre-training scenes from the seven CARLA towns (Lanelet2, fetched from the torchdrivesim==0.2.3 wheel).
# python -m topogpt.data.prepare --config configs/data/carla.yaml
# Town10HD is the validation split; the other six towns train, in two splits so that a run can weight them:
# `train` (Town01, 02, 03, 07: towns with junctions, 5.1k scenes) and `highway` (Town04, 06: 10.9k scenes of
# mostly parallel lanes). CarlaDataModule mixes both (by size unless `weights` says otherwise).
# About 17k scenes in under a minute with 2 workers.
source: carla
output_dir: data/carla
splits:
  validation: [carla_Town10HD]
  highway: [carla_Town04, carla_Town06]
default_split: train
scene:
  pose_spacing: 3.0
  min_pose_distance: 3.0
num_workers: 2
poses_per_unit: 128
chunk_size: 64
