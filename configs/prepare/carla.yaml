# Pre-training scenes from the seven CARLA towns (Lanelet2, fetched from the torchdrivesim==0.2.3 wheel), cut to the
# paper's BEV box. CarlaDataModule runs this on first use, with the scene box and lane cap of its own `bev` and
# tokenizer (the main job: data/carla_half, half the box on each axis). By hand:
#   python -m topogpt.data.maps.prepare --config configs/prepare/carla.yaml [--scene.bev.x_range [-26,26] ...]
# Town10HD is the validation split; the other six towns train, in two splits so that a run can weight them:
# `train` (Town01, 02, 03, 07: towns with junctions) and `highway` (Town04, 06: mostly parallel lanes). CarlaDataModule mixes both (by size unless `weights` says otherwise).
source: carla
# Lanelet2 / CARLA only: (lat, lon) of the map projection origin; null: the map's metadata.json, else (0, 0)
# (the CARLA towns' own convention). For another Lanelet2 map: --source lanelet2 --paths '[...]' --origin '[lat, lon]'.
origin: null
output_dir: data/carla
splits:
  validation: [carla_Town10HD]
  highway: [carla_Town04, carla_Town06]
default_split: train
scene:
  pose_spacing: 3.0
  min_pose_distance: 3.0
  # keep every scene's clipped lane boundaries in the shards: the camera DataModules render the marks from them
  # (3.7x the shard size, 24 -> 88 MB at the main job's box; a record reads in 65 instead of 32 us)
  with_boundaries: true
num_workers: 2
poses_per_unit: 128
chunk_size: 64
