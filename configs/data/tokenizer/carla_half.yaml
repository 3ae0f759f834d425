# The CPU main job's tokenizer: at most 60 lanes a scene, each lane's start, then its end, then its inner points
# (`ends_first`, our option; the other fields are TokenizerConfig's defaults). Not a run file: it is the
# `init_args.tokenizer` value that configs/data/carla_half.yaml, configs/data/carla_half_cameras.yaml and
# configs/finetune/predict_carla_{A,B}.yaml name beside their box (configs/data/bev/carla_half.yaml), so the
# pre-training data, the fine-tuning data and the exported frames they predict share one token layout.
max_lanes: 60
point_order: ends_first
