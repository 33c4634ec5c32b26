# `gom-graph demo`: one small synthetic test scene mapped on CPU in a few minutes, on the
# design card's path: kiss-icp odometry, then the graph with the objects, then the meshes.
# Applied on top of default.yaml; --config and --set still override it.
odometry:
  source: kiss-icp
backend:
  rounds: 2
  refine_iterations: 20
  lm_max_iterations: 8
  factor:
    max_pixels: 56
    render:
      n_samples: 24
mapper:
  iterations: 20
  rays_per_iteration: 128
  points_per_iteration: 128
  mesh_resolution: 40
evaluation:
  num_samples: 3000
