#!/usr/bin/env bash
# The whole path on the CPU, from maps to a scored submission: pre-train the prior on the CARLA towns (the main job),
# fine-tune it on rendered cameras with LoRA (configs/finetune/carla_tiny.yaml), export the held-out Town10HD in
# the OpenLane-V2 layout, predict it from the fine-tuned checkpoint alone, and score the submission with
# python -m topogpt.evaluate. 21 minutes on a 2-core EPYC with native bf16 (13 + 6 for the two fits, 1 for the
# export, 2 for predict; docs/results.md), at most about 66 on a slower host, where each fit stops at its 28-minute
# guard. Every step is safe to rerun.
#   bash scripts/setup.sh && bash scripts/whole_path.sh
# PRETRAINED=<checkpoint> skips the pre-training. REHEARSE=1 runs the same path at tiny sizes (the rehearsal fragments
# configs/rehearse/*.yaml, 4 exported frames) in a few minutes: what tests/rehearsal runs. TOPOGPT_WORK=<dir> keeps
# data/ and runs/ there instead of in the checkout.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "${TOPOGPT_WORK:-$ROOT}"
mkdir -p runs
c() { printf -- '--config\n%s\n' "$ROOT/configs/$1"; }
mapfile -t PRE < <(c pretrain/base.yaml; c pretrain/carla_tiny.yaml)
mapfile -t FT < <(c finetune/base.yaml; c finetune/carla_tiny.yaml)
mapfile -t PREDICT < <(c finetune/base.yaml; c finetune/carla_tiny.yaml; c finetune/predict_carla_A.yaml)
EXPORT=()
if [ -n "${REHEARSE:-}" ]; then
  mapfile -t -O "${#PRE[@]}" PRE < <(c rehearse/pretrain.yaml)
  mapfile -t -O "${#FT[@]}" FT < <(c rehearse/finetune.yaml)
  mapfile -t -O "${#PREDICT[@]}" PREDICT < <(c rehearse/finetune.yaml)
  EXPORT=(--limit 4)
fi
newest() { ls -t runs/topogpt/*/checkpoints/last.ckpt 2>/dev/null | head -1; }
if [ -z "${PRETRAINED:-}" ]; then
  python "$ROOT/cli.py" fit "${PRE[@]}"
  PRETRAINED=$(newest)
fi
ln -sfn "$(realpath "$PRETRAINED")" runs/pretrain_main.ckpt  # the fine-tuning sweeps read it there
python "$ROOT/cli.py" fit "${FT[@]}" --model.init_args.pretrained runs/pretrain_main.ckpt
FINETUNED=$(newest)
[ -f data/openlanev2_carla_A/data_dict_subset_A_val.pkl ] || \
  python -m topogpt.data.openlanev2.export --config "$ROOT/configs/export/carla_A.yaml" --splits '{val: validation}' "${EXPORT[@]}"
python "$ROOT/cli.py" predict "${PREDICT[@]}" --ckpt_path "$FINETUNED"
python -m topogpt.evaluate --gt data/openlanev2_carla_A/data_dict_subset_A_val.pkl \
  --pred runs/submission_carla_A.pkl --json runs/submission_carla_A.json
