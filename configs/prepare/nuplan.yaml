# Pre-training scenes from nuPlan maps (your own copy of the nuPlan maps and, optionally, log databases).
# python -m topogpt.data.maps.prepare --config configs/prepare/nuplan.yaml \
#   --paths '["/data/nuplan/maps/us-nv-las-vegas-strip/*/map.gpkg"]' --log_paths '["/data/nuplan/splits/mini/*.db"]'
# With log_paths: one map per log (ego poses from the log, subsampled every min_pose_distance metres),
# splits by log name; without: poses sampled along the lanes, splits by map (city) name (stats.json: pose_source
# per map, "logs" or "sampled along lanes", and the pose_sources counts).
# Validation holds out a stable 2 % of those names (by hash, `share:0.02`; at least one): whole logs with log_paths,
# else whole maps (one of the four cities). List names instead (fnmatch patterns) to choose them yourself.
source: nuplan
paths: []
log_paths: []
output_dir: data/nuplan
splits:
  validation: ["share:0.02"]
default_split: train
scene:
  pose_spacing: 10.0
  min_pose_distance: 10.0
num_workers: 8
poses_per_unit: 256
chunk_size: 64
