# The main job: pre-train a small TopoGPT prior on the CARLA towns on 2 CPU cores in <= 30 minutes.
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
# Scenes of half the paper's BEV range on each axis (x +-26 m, y +-16 m): prepares data/carla_half on first
# use (Town10HD held out for validation), then trains with global augmentation and condition degradation;
# validates every 800 steps on 320 Town10HD scenes and greedy-decodes 16 of them (val/M-P, val/M-R, val/M-T;
# images under runs/csv/version_*/samples). 3,200 steps took 25 min 54 s here (2-core Xeon); greedy M-P / M-R on
# 200 Town10HD scenes 28.7 / 23.4 % from the full raster, 30.2 / 23.4 % with half its lanes removed (README; the
# paper's token order: 18.1 / 21.6 and 16.7 / 18.9 %; also stride 16 without the endpoint loss, 6,000 steps in
# 26 min 22 s: M-R 21.9 / 16.6 %; configs/sweeps/cpu_prior.yaml).
# bf16 autocast where the CPU has native bf16 (AMX / AVX512-BF16: 1.3x a fp32 step here); elsewhere the
# CLI falls back to fp32 with a warning.
trainer:
  accelerator: cpu
  devices: 1
  precision: bf16-mixed
  max_time: "00:00:28:00"
  max_epochs: 100
  max_steps: 3200
  val_check_interval: 800
  check_val_every_n_epoch: null
  limit_val_batches: 20  # 320 Town10HD scenes
model:
  init_args:
    config:
      name: carla-tiny
      n_layer: 4
      n_embd: 128
      n_head: 4
      # Stride 8: 10 x 16 scene tokens of 3.25 m on the half-range raster (stride 16: 5 x 8 of 6.5 m). Steps take
      # 1.55x as long; 1,500-step runs: val/loss 3.27 against 3.52, M-R 14.1 / 12.2 % against 10.2 / 7.8 %.
      encoder_channels: [32, 64, 128]
      attention_kernel: math  # 25 % faster training steps on the CPU than its flash kernel (batch 32)
      # Shared per-column / per-row terms on the point tokens' embedding and logits: with them the
      # tiny prior learns to read its raster within minutes. Single random lanes, 300 steps at lr 1e-3,
      # validation loss with the true raster vs another scene's: 3.55 vs 5.80 with them, 5.28 vs 5.65
      # without, no gap at all with CoordConv (encoder_coords), nor for the plain model at lr 3e-3
      # (python benchmarks/probe_conditioning.py synthetic --help).
      point_axis_embedding: true
      point_axis_head: true
      # Scene-aligned point logits + embeddings (ALST.ScenePointHead): each scene token is expanded into
      # features of the point cells it covers and the decoder points at them. 250 steps: val loss 4.59
      # (stride 16) / 4.80 (stride 32) with it, 5.15 without (stride 32); the loss gap between the true and
      # another scene's raster grows from 0.005 nats (0.07 after 1800 steps) to 1.35.
      point_scene_head: true
      point_scene_embedding: true
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 0.001
        weight_decay: 0.05
    scheduler:
      class_path: topogpt.lightning.pretrain.WarmupCosineLR
      init_args:
        warmup_steps: 300
        max_steps: 3200
    # Auxiliary start / end heat-map loss on the scene point head's cells (PretrainModule): lanes that end inside
    # the box, at forks and merges, are 71 % of the Town10HD lanes and the ones the prior misses. 1,500-step runs:
    # val/loss 3.48 against 3.52, M-R 12.8 / 11.3 % against 10.2 / 7.8 %, for 8 % more time per step.
    endpoint_loss_weight: 0.5
    point_label_sigma: 0.75  # Gaussian point targets over neighbouring cells (metres); val/loss stays one-hot
    # Greedy decoding never repeats a lane (start and end in the same cells as an earlier lane's): the tiny
    # prior otherwise emits duplicates; real scenes hold exact repeats only where the BEV edge cuts a fork.
    decode_distinct_radius: 0
    eval_every_n_epochs: 1
    num_eval_samples: 16
data:
  init_args:
    # Half the paper's BEV range on each axis (configs/data/carla_half.yaml): 10.7 lanes per validation scene
    # instead of 19.7, 0.8 x 0.5 m bins; at stride 16 (40 scene tokens instead of 160) a step takes 0.26 s instead
    # of 0.6 s. The whole main job at the paper's range (2,721 steps in 28 min): M-R 5.8 / 7.7 % (figures marked
    # "cut-off" here were scored at the best-F1 confidence cut-off that tools.prior used before 2026-12-15).
    data_dir: data/carla_half
    prepare_config: configs/data/carla_half.yaml
    raster: {x_range: [-26.0, 26.0], y_range: [-16.0, 16.0], width: 128, height: 80}
    # Tokens as in the paper (lanes sorted on [xmin, ymin, xmax, ymax], Bezier control points). The two tokenizer
    # options lower the teacher-forced loss but not the greedy M-R (whole main job each at the paper's range,
    # 200 Town10HD scenes, M-R from the full / half raster, cut-off): paper 5.8 / 7.7 %; `sort_key: start` 4.4 / 6.0;
    # `point_param: on_curve` 5.1 / 5.9; both 4.6 / 6.8 (README, configs/sweeps/lane_tokens.yaml).
    # Town10HD (validation) is a town of junctions; the junction towns are 1/3 of the training scenes by size.
    # Drawn 4 : 1 against the highway towns: val/loss 4.55 vs 4.74 at step 250 (short runs, same seed).
    # `point_order: ends_first` (our option): each lane's tokens are its start, its end, then the inner points, so
    # the decoder names where a lane ends (a fork, a merge, the border) before it draws the shape; in the paper's
    # order the end is implicit in the first inner point. The tiny prior gets the start right far more often than
    # the end (greedy lanes of the paper-order main job: 77 % start within 2 m of a GT start, 55 % end near a GT
    # end). 1,500-step runs: M-R 16.9 / 17.2 % against 16.3 / 14.8 % (full / half raster), M-P 15.8 / 19.4 against
    # 11.5 / 12.2 %; the whole main job: see README. With ends first, `sort_key: start` as well: the whole main job
    # 23.8 / 23.4 % against 23.4 / 23.4 % (at5agzru against bxoq63nh), so the paper's sort stays.
    tokenizer: {x_range: [-26.0, 26.0], y_range: [-16.0, 16.0], max_lanes: 60, point_order: ends_first}
    weights: [0.8, 0.2]  # train (Town01, 02, 03, 07), highway (Town04, 06)
    # Batch 16: at equal wall time (~5.3 min) val/loss 4.13 after 500 steps, against 4.51 for batch 32 x 250
    # steps and 4.17 for batch 8 x 1000 (whose steps are bound by the data loader, 0.37 s vs 0.27 s compute).
    # At half the range and stride 16, the whole main job with batch 32 (3,317 steps in 28 min): M-R 17.7 / 13.8 %
    # against 19.7 / 14.8 % for batch 16 (cut-off).
    batch_size: 16
    num_workers: 1
