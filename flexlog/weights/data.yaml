# The data recipe of the shipped weights: 600 scenes of the training corpus (validation scenes, every 10th, draw
# the held-out corpus_val shapes), grasps labelled at the decode depth of 1.5 cm only.
# python -m flexlog.data --out DATA --config_file flexlog/weights/data.yaml --workers 2
seed: 0
scenes: 600
shard_size: 10
split: corpus
val_every: 10
annotation:
  depths: [0.015]
