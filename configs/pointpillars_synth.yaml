# PointPillars at CPU-trainable size on the built-in simulator (range +-32 m).
# The ego frame is the LiDAR frame, so the simulated road lies at z = -1.84 m.
# Pillar sizes 0.25 / 0.32 / 0.5 m give 256 / 200 / 128 cell grids (multiples of stride 8).
model:
  name: pointpillars_synth
  arch: pointpillars
  point_range: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]
  pillar_sizes: [0.25, 0.32, 0.5]
  max_points_per_frame: 300000
  pfe:
    channels: [32]
  bev:
    layer_nums: [2, 3, 3]
    layer_strides: [2, 2, 2]
    num_filters: [32, 64, 128]
    upsample_factors: [0.5, 1.0, 2.0]
    num_upsample_filters: [64, 64, 64]
  head:
    shared_channels: 32
    head_channels: 32
    score_threshold: 0.1
    max_detections: 500
    nms: circle
train:
  epochs: 8
  batch_size: 2
  lr: 0.003
  weight_decay: 0.01
  grad_clip: 10.0
  checkpoint_every: 100
  keep_checkpoints: 2
  seed: 0
  num_workers: 0
  augment:
    flip_x: true
    flip_y: true
    rotation: 0.7853981633974483   # pi / 4
    scale: [0.95, 1.05]
    translation_std: [0.2, 0.2, 0.2]
  # resolutions: [0.25, 0.32, 0.5]   # default: model.pillar_sizes
data:
  recipe: train
  seeds: [0, 40]            # half-open: scenes 0..39
  keyframes_per_scene: 10
  cache_dir: cache/sim_train
