# The main job with its joint tokens weighed 4 times in the training cross-entropy (PretrainModule joint_loss_weight,
# our option): a lane's start where another lane ends and its end where another starts, the tokens that make the
# graph's forks and merges. Topology and recall up, precision down (docs/results.md "Topology").
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \
#     --config configs/experiment/carla_tiny_joints.yaml
# Add --config configs/experiment/carla_tiny_x4.yaml for its 12,000-step curve.
model:
  init_args:
    joint_loss_weight: 4.0
