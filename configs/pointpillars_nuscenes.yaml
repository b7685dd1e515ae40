# PointPillars at the paper's nuScenes scale (range +-51.2 m, z -5..3 m).
# Pillar sizes 0.2 / 0.256 / 0.4 m give 512 / 400 / 256 cell grids (multiples of stride 8).
model:
  name: pointpillars_nuscenes
  arch: pointpillars
  point_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
  pillar_sizes: [0.2, 0.256, 0.4]
  max_points_per_frame: 400000
  pfe:
    channels: [64]
  bev:
    layer_nums: [3, 5, 5]
    layer_strides: [2, 2, 2]
    num_filters: [64, 128, 256]
    upsample_factors: [0.5, 1.0, 2.0]
    num_upsample_filters: [128, 128, 128]
  head:
    shared_channels: 64
    head_channels: 64
    score_threshold: 0.1
    max_detections: 500
    nms: circle
train:
  epochs: 20
  batch_size: 4
  lr: 0.003
  weight_decay: 0.01
  grad_clip: 10.0
  checkpoint_every: 1000
  seed: 0
  num_workers: 4
  augment:
    flip_x: true
    flip_y: true
    rotation: 0.7853981633974483   # pi / 4
    scale: [0.95, 1.05]
    translation_std: [0.5, 0.5, 0.5]
data:
  path: data/nuscenes       # nuScenes layout (v1.0-trainval)
  split: train
  sweeps: 10
