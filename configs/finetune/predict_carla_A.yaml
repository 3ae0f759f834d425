# Predict the held-out town with a fine-tuned CPU main job and write an OpenLane-V2 submission: the exported
# Town10HD frames (configs/export/carla_A.yaml, half resolution, read at 1/8 of that = the job's 1/16), the
# main job's box and tokenizer, greedy decoding; then score it like any OpenLane-V2 method:
#   python -m topogpt.data.openlanev2.export --config configs/export/carla_A.yaml --splits '{val: validation}'
#   python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
#     --config configs/finetune/predict_carla_A.yaml --ckpt_path <fine-tuning run>/checkpoints/last.ckpt
#   python -m topogpt.evaluate --gt data/openlanev2_carla_A/data_dict_subset_A_val.pkl --pred runs/submission_carla_A.pkl
# With configs/finetune/openlanev2_A.yaml instead of carla_tiny.yaml it also fine-tunes the main job's prior on the
# exported frames themselves (`fit ... --model.init_args.pretrained <pre-training main job>/checkpoints/last.ckpt`).
data:
  class_path: topogpt.data.openlanev2.datamodule.OpenLaneV2DataModule
  init_args:
    root: data/openlanev2_carla_A
    subset: A
    image_scale: 0.125
    batch_size: 16
    num_workers: 1
    bev: ../data/bev/carla_half.yaml  # the main job's half box
    tokenizer: ../data/tokenizer/carla_half.yaml  # the main job's tokenizer: 60 lanes, ends first
trainer:
  logger: false
  callbacks:
    - class_path: topogpt.lightning.submission.SubmissionWriter
      init_args:
        output: runs/submission_carla_A.pkl
        method: topogpt-carla-tiny
