# The second training stage of the shipped LoG (flexlog/weights/log.pt): the first stage (train.yaml, 7 epochs
# with the spec's soft anchor labels cos(angle / 2)) fine-tuned for 2 epochs on the same data with Gaussian soft
# anchor labels (sigma 12 deg), which tell neighbouring anchors apart (see README "Training").
# python -m flexlog.train --data DATA --out RUN --config_file flexlog/weights/finetune.yaml \
#     --config_text "{log: {init: STAGE1/log.pt}}" --what log
seed: 1
val_every: 10
threads: 2
checkpoint_every: 500
log:
  epochs: 2
  batch_size: 64
  lr: 0.0003
  final_lr_ratio: 0.02
  warmup_steps: 100
  weight_decay: 0.01
  grad_clip: 10.0
  shift_epochs: 0
  shift_update_every: 300000
  mirror: true
  rotate_steps: 1
  anchor_sigma_deg: 12.0
