# The trainer of a rehearsal: one CPU process in fp32, two training steps, one validation batch, a checkpoint, a log
# line every step. Not a run file: it is the `trainer` value that configs/rehearse/pretrain.yaml and
# configs/rehearse/finetune.yaml name; it replaces only these keys of the run's trainer.
accelerator: cpu
devices: 1
strategy: auto
precision: 32-true
max_steps: 2
limit_train_batches: 2
val_check_interval: 1.0
check_val_every_n_epoch: 1
limit_val_batches: 1
num_sanity_val_steps: 0
log_every_n_steps: 1
