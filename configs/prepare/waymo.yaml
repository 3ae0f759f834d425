# Pre-training scenes from Waymo Open Motion Scenario TFRecords (your own copy; no TensorFlow needed).
# python -m topogpt.data.maps.prepare --config configs/prepare/waymo.yaml \
#   --paths '["/data/womd/scenario/training/training.tfrecord-*"]'
# One map per scenario, ego poses = the SDC's valid states subsampled every min_pose_distance metres (a scenario
# without them: poses sampled along its lanes; stats.json's pose_source / pose_sources say which).
# A bad file (empty, truncated, CRC mismatch, not a Scenario) stops prepare with an error naming it and the record.
# Validation holds out whole scenarios (each its own map): a stable 2 % of the scenario ids (by hash,
# `share:0.02`; at least one). Nearby scenarios of one city can share roads; for a held-out set of other places,
# prepare the official validation files instead (--splits '{}' --default_split validation, another output_dir).
source: waymo
paths: []
output_dir: data/waymo
splits:
  validation: ["share:0.02"]
default_split: train
scene:
  min_pose_distance: 10.0
num_workers: 8
poses_per_unit: 256
chunk_size: 64
