# The CPU main job's BEV box: half the paper's on each axis (x +-26 m, y +-16 m, a 128 x 80 px raster; the point
# bins are BEVGrid's). Not a run file: it is the `init_args.bev` value that configs/data/carla_half.yaml,
# configs/data/carla_half_cameras.yaml and configs/finetune/predict_carla_{A,B}.yaml name, so the pre-training
# data, the fine-tuning data and the exported frames they predict share one box; its tokenizer is
# configs/data/tokenizer/carla_half.yaml. tests/configs/test_config_layers.py checks all of them resolve to both.
x_range: [-26.0, 26.0]
y_range: [-16.0, 16.0]
raster_size: [80, 128]
