#!/usr/bin/env bash
# The whole path on the CPU, from maps to a scored submission: pre-train the prior on the CARLA towns (the main job),
# fine-tune it on rendered cameras with LoRA (configs/finetune/carla_tiny.yaml), export the held-out Town10HD in
# the OpenLane-V2 layout, predict it, and score the submission with python -m topogpt.evaluate. About 66 minutes on
# 2 CPU cores: 28 + 28 for the two fits, 2 for the export, 7 for predict (docs/results.md). Skip the pre-training
# with PRETRAINED=<checkpoint>; every step is safe to rerun.
#   bash scripts/setup.sh && bash scripts/whole_path.sh
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs
newest() { ls -t runs/topogpt/*/checkpoints/last.ckpt 2>/dev/null | head -1; }
if [ -z "${PRETRAINED:-}" ]; then
  python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml
  PRETRAINED=$(newest)
fi
ln -sfn "$(realpath "$PRETRAINED")" runs/pretrain_main.ckpt  # the fine-tuning sweeps read it there
python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
  --model.init_args.pretrained runs/pretrain_main.ckpt
FINETUNED=$(newest)
[ -f data/openlanev2_carla_A/data_dict_subset_A_val.pkl ] || \
  python -m topogpt.data.export --config configs/export/carla_A.yaml --splits '{val: validation}'
python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/carla_tiny.yaml \
  --config configs/finetune/predict_carla_A.yaml --model.init_args.pretrained runs/pretrain_main.ckpt \
  --ckpt_path "$FINETUNED"
python -m topogpt.evaluate --gt data/openlanev2_carla_A/data_dict_subset_A_val.pkl \
  --pred runs/submission_carla_A.pkl --json runs/submission_carla_A.json
