# The training config of the shipped weights (flexlog/weights/log.pt and heatmap.pt): TrainConfig's defaults,
# written out, with Gaussian soft anchor labels (sigma 12 deg; the default 0 is the spec's cos(angle / 2)), and
# 5 LoG epochs, which keep data and training of the 600 corpus scenes (about 300 k regions) within 2.5 h on 2 cores.
# python -m flexlog.train --data DATA --out RUN --config_file flexlog/weights/train.yaml
seed: 0
val_every: 10
threads: 2
checkpoint_every: 500
log:
  epochs: 5
  batch_size: 64
  lr: 0.001
  final_lr_ratio: 0.02
  warmup_steps: 300
  weight_decay: 0.01
  grad_clip: 10.0
  shift_epochs: 2
  shift_update_every: 300000
  mirror: true
  rotate_steps: 1
  anchor_sigma_deg: 12.0
heatmap:
  epochs: 12
  batch_size: 16
  lr: 0.002
  weight_decay: 0.0001
  focal_gamma: 2.0
  flip: true
# The graspness network: the heatmap network's settings and epochs, on the same 600 scenes.
graspness:
  epochs: 12
  batch_size: 16
  lr: 0.002
  weight_decay: 0.0001
  focal_gamma: 2.0
  flip: true
