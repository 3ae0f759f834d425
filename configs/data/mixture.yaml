# The paper's pre-training data: Argoverse 2, nuPlan and Waymo Open Motion map scenes at the paper's BEV box, mixed
# by size. Prepare each source first (python -m topogpt.data.maps.prepare --config configs/prepare/<source>.yaml ...);
# configs/pretrain/paper.yaml uses it.
class_path: topogpt.data.batches.datamodule.LaneGraphDataModule
init_args:
  data_dir: [data/av2, data/nuplan, data/waymo]
  batch_size: 128  # per GPU
  num_workers: 8
  pad_to_max_length: true
