# Predict with a fine-tuned checkpoint and write an OpenLane-V2 submission (the devkit's format: 11 points per lane with
# z, confidences, 0 / 1 topology_lclc), gathered from every rank. Add it to the run's files; the checkpoint holds every
# weight, so no `pretrained` is needed:
#   python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/openlanev2_A.yaml \
#     --config configs/finetune/submission.yaml --ckpt_path <fine-tuning run>/checkpoints/last.ckpt
#   python -m topogpt.evaluate --gt data/OpenLane-V2/data_dict_subset_A_val.pkl --pred runs/submission.pkl
trainer:
  logger: false
  callbacks:
    - class_path: topogpt.lightning.submission.SubmissionWriter
      init_args:
        output: runs/submission.pkl
        method: topogpt
