# Pre-training scenes from Argoverse 2 map archives (your own copy of AV2 Motion Forecasting / Sensor).
# python -m topogpt.data.maps.prepare --config configs/prepare/av2.yaml --paths '["/data/av2/train/*/log_map_archive_*.json"]'
# One map per log. Scene poses: the ego track of the motion-forecasting scenario parquet beside the archive
# (scenario_<id>.parquet in the same directory), else sampled along the centerlines; stats.json names the source of
# each map's poses (maps[].pose_source: "logs" or "sampled along lanes") and counts them (pose_sources).
# Validation holds out whole logs: a stable 2 % of the log ids (by hash, `share:0.02`; at least one log), so no
# validation scene shares a map with a training scene. List logs instead (fnmatch patterns) to choose them yourself.
source: av2
paths: []
output_dir: data/av2
splits:
  validation: ["share:0.02"]
default_split: train
scene:
  pose_spacing: 10.0
  min_pose_distance: 10.0
num_workers: 8
poses_per_unit: 256
chunk_size: 64
