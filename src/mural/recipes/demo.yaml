# A small, fast scene for demos and smoke tests: shorter road and range, fewer rays.
name: demo
first_seed: 20000
road:
  segment_length: 120.0
  lanes_per_direction: 1
  intersection: true
  cross_road_length: 60.0
density:
  car: 10.0
  truck: 2.0
  bus: 1.0
  trailer: 1.0
  construction_vehicle: 1.0
  pedestrian: 10.0
  motorcycle: 2.0
  bicycle: 2.0
  traffic_cone: 4.0
  barrier: 4.0
distractors:
  poles_per_100m: 6.0
  trees_per_100m: 3.0
  facade_coverage: 0.6
sensor:
  beams: 16
  azimuth_steps: 512
  max_range: 40.0
keyframes:
  sweeps_per_keyframe: 5
  keyframe_interval: 5
ego:
  speed: {min: 5.0, max: 8.0}
