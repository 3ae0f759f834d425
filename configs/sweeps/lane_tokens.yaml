# How lanes become tokens, 2 x 2 x 2 on the main-job settings (LaneTokenizer options; the paper's is the first
# of each): lane order sort_key extent ([xmin, ymin, xmax, ymax]) / start ([start x, start y, end x, end y]), what
# the four point tokens quantise, point_param control (Bezier control points) / on_curve (curve points at t = 0,
# 1/3, 2/3, 1), and their order, point_order paper (p0 p1 p2 p3) / ends_first (p0 p3 p1 p2, the main job's).
#   python scripts/sweep.py configs/sweeps/lane_tokens.yaml [--run | --wandb sweep.yaml]
configs: [configs/pretrain/base.yaml, configs/pretrain/carla_tiny.yaml]
method: grid
metric: {name: val/loss, goal: minimize}
parameters:
  # dotted keys: each merges into the main job's tokenizer dict (its max_lanes stays)
  data.init_args.tokenizer.sort_key:
    values: [extent, start]
  data.init_args.tokenizer.point_param:
    values: [control, on_curve]
  data.init_args.tokenizer.point_order:
    values: [paper, ends_first]
