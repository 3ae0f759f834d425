# The paper's fine-tuning on OpenLane-V2 subset B (six nuScenes cameras), for GPUs: ResNet-50 from ImageNet,
# the BEV lift at the paper's box, N_flow = 6, LoRA on ALST, 24 epochs, 8 GPUs x batch 8 (configs/trainer/gpu.yaml).
# Name a checkpoint of the paper's pre-training (configs/pretrain/paper.yaml with S / M / L: the same box and
# tokenizer as this data):
#   python cli.py fit --config configs/finetune/base.yaml --config configs/finetune/openlanev2_B.yaml \
#     --config configs/trainer/gpu.yaml --model.init_args.pretrained <paper pre-training>/checkpoints/last.ckpt
# Then predict the validation split into a submission and score it (the fine-tuned checkpoint holds every weight):
#   python cli.py predict --config configs/finetune/base.yaml --config configs/finetune/openlanev2_B.yaml \
#     --config configs/finetune/submission.yaml --ckpt_path <fine-tuning run>/checkpoints/last.ckpt
#   python -m topogpt.evaluate --gt data/OpenLane-V2/data_dict_subset_B_val.pkl --pred runs/submission.pkl
# Tables 3-5: configs/sweeps/openlanev2_B_{schemes,losses,steps}.yaml. Rehearse on the CPU first:
# configs/rehearse/finetune.yaml (tests/rehearsal runs this file that way).
# It is subset A's run (configs/finetune/openlanev2_A.yaml, included by `config:` first) with three settings changed,
# written as dotted keys: they apply on top of A's values, where a nested `model:` / `data:` block here would start
# again from base.yaml's.
config: openlanev2_A.yaml
model.init_args.height.mode: constant  # subset B: z = 0 (the ego frame on the road; OpenLane-V2 B lanes lie on it)
model.init_args.height.value: 0.0
data.init_args.subset: B
