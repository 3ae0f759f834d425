# TopoGPT-L (91.3 M parameters in the paper) with the paper's recipe; goes after configs/pretrain/paper.yaml:
#   python cli.py fit --config configs/pretrain/base.yaml --config configs/pretrain/paper.yaml \
#     --config configs/pretrain/L.yaml --config configs/trainer/gpu.yaml
model:
  init_args:
    preset: topogpt-l
