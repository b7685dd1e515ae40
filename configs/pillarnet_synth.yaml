# PillarNet sized to train on a 2-core CPU on the built-in simulated benchmark.
# Sparse 2D ResNet (stride 8) + a one-level dense neck upsampling to stride 4.
model:
  name: pillarnet_synth
  arch: pillarnet
  point_range: [-32.0, -32.0, -3.0, 32.0, 32.0, 3.0]
  pillar_sizes: [0.25, 0.32, 0.5]        # grids 256 / 200 / 128
  pfe: {channels: [32]}
  sparse: {channels: [32, 64, 128, 128], blocks_per_stage: 1}
  bev:
    layer_nums: [3]
    layer_strides: [1]
    num_filters: [128]
    upsample_factors: [2.0]
    num_upsample_filters: [96]
  head: {shared_channels: 32, head_channels: 32}
train:
  epochs: 8
  batch_size: 2
  lr: 0.003
  checkpoint_every: 100
data:
  recipe: train
  seeds: [0, 40]
  keyframes_per_scene: 10
  cache_dir: cache/sim_train   # shared with the other synth configs (same recipe, seeds, frames)
