# The CPU main job's data with cameras: the scenes of configs/data/carla_half.yaml (same box, raster and tokenizer,
# so a checkpoint pre-trained on it fine-tunes here) with subset A's seven cameras rendered for every scene at 1/16
# of Argoverse 2's resolution, and no condition degradation (a pre-training setting: fine-tuning reads the GT raster,
# never the degraded condition, so drawing one would be wasted work).
# configs/finetune/carla_tiny.yaml uses it.
class_path: topogpt.data.batches.datamodule.CarlaDataModule
init_args:
  data_dir: data/carla_half
  bev: bev/carla_half.yaml  # the half box
  tokenizer: tokenizer/carla_half.yaml  # the main job's tokenizer: 60 lanes, ends first
  weights: [0.8, 0.2]
  batch_size: 4
  num_workers: 1
  degradation: null
  sensors:
    rig: openlanev2_A
    scale: 0.0625
    jitter: true
    pad_to: 16  # 97 x 128 views on 112 x 128 canvases
