# Rendered CARLA frames in the OpenLane-V2 layout, subset B's six cameras at half resolution (800 x 450 px per
# view): the training towns as `train`, held-out Town10HD as `val`.
#   python -m topogpt.data.openlanev2.export --config configs/export/carla_B.yaml [--limit 200]
data_dir: data/carla_half
output_dir: data/openlanev2_carla_B
subset: B
splits:
  train: train
  val: validation
scale: 0.5
frames_per_segment: 40
jpeg_quality: 92
seed: 0
