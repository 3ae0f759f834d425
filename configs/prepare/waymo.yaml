# Pre-training scenes from Waymo Open Motion Scenario TFRecords (your own copy; no TensorFlow needed).
# python -m topogpt.data.prepare --config configs/prepare/waymo.yaml \
#   --paths '["/data/womd/scenario/training/training.tfrecord-*"]'
# One map per scenario, ego poses = the SDC's valid states subsampled every min_pose_distance metres.
# Splits go by scenario id (fnmatch patterns); prepare the official validation files into another output_dir.
source: waymo
paths: []
output_dir: data/waymo
splits: {}
default_split: train
scene:
  min_pose_distance: 10.0
num_workers: 8
poses_per_unit: 256
chunk_size: 64
