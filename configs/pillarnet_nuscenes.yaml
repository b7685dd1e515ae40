# PillarNet at the paper's scale on nuScenes (pillars 0.1 / 0.128 / 0.2 m at +-51.2 m).
# Needs the nuScenes dataset and, to train in reasonable time, a CUDA GPU.
model:
  name: pillarnet_nuscenes
  arch: pillarnet
  point_range: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]
  pillar_sizes: [0.1, 0.128, 0.2]        # grids 1024 / 800 / 512
  pfe: {channels: [32]}
  sparse: {channels: [32, 64, 128, 256], blocks_per_stage: 2}
  bev:
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_factors: [1.0, 2.0]
    num_upsample_filters: [128, 128]
  head: {shared_channels: 64, head_channels: 64}
train:
  epochs: 20
  batch_size: 4
  lr: 0.003
  checkpoint_every: 500
data:
  path: data/nuscenes
  split: train
  sweeps: 10
