# Rendered CARLA frames in the OpenLane-V2 layout, subset A's seven cameras at half resolution (1024 x 775 px
# per landscape view): the training towns as `train`, held-out Town10HD as `val`. For the OpenLane-V2
# DataModule's tests at full scale, and for other methods to train on our data.
#   python -m topogpt.data.openlanev2.export --config configs/export/carla_A.yaml [--limit 200]
data_dir: data/carla_half
output_dir: data/openlanev2_carla_A
subset: A
splits:
  train: train
  val: validation
scale: 0.5
frames_per_segment: 32
jpeg_quality: 92
seed: 0
