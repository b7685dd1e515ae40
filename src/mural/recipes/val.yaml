# Training distribution of simulated scenes. `val` is the same distribution; the split comes
# from the seeds: train uses seeds 0, 1, 2, ... and val 10000, 10001, ...
name: val
first_seed: 10000
road:
  segment_length: 200.0
  lanes_per_direction: 2
  lane_width: 3.5
  bike_lane_width: 1.5
  parking_width: 2.5
  sidewalk_width: 3.5
  intersection: true
  intersection_position: {min: 0.3, max: 0.7}
  cross_road_length: 120.0
density:        # expected objects per 100 m of road (main + crossing road)
  car: 12.0
  truck: 2.0
  bus: 1.0
  trailer: 0.8
  construction_vehicle: 0.6
  pedestrian: 10.0
  motorcycle: 1.5
  bicycle: 2.0
  traffic_cone: 4.0
  barrier: 4.0
behaviour:
  vehicle_speed: {min: 5.0, max: 14.0}
  cycle_speed: {min: 2.0, max: 6.0}
  pedestrian_speed: {min: 0.8, max: 1.8}
  vehicle_parked_fraction: 0.4
  vehicle_stopped_fraction: 0.1
  cycle_parked_fraction: 0.3
  pedestrian_standing_fraction: 0.3
  pedestrian_crossing_fraction: 0.2
  size_jitter: 0.08
distractors:
  poles_per_100m: 6.0
  trees_per_100m: 4.0
  facade_coverage: 0.6
sensor:         # nuScenes Velodyne HDL-32E
  beams: 32
  elevation_min_deg: -30.67
  elevation_max_deg: 10.67
  azimuth_steps: 1100
  rate_hz: 20.0
  max_range: 70.0
  min_range: 1.0
  height: 1.84
  range_noise_sigma: 0.02
  dropout: 0.05
keyframes:
  sweeps_per_keyframe: 10
  keyframe_interval: 10
ego:
  speed: {min: 4.0, max: 12.0}
  lane: 0
