# `gom-graph demo`: a small synthetic test scene mapped on CPU in a few minutes.
# Applied on top of default.yaml; --config and --set still override it.
odometry:
  source: ground-truth
evaluation:
  num_samples: 3000
