# gom-graph default configuration. Every key is optional; unknown keys are errors.
# Override any value on the command line: --set section.key=value (value parsed as YAML).
seed: 0
dataset:
  format: synthetic        # registry.DATASETS: synthetic, tum, scannet
  stride: 1                # use every stride-th frame
  max_frames: null         # null = all frames
  options: {}              # extra loader keyword arguments
odometry:
  source: ground-truth     # registry.POSE_SOURCES: kiss-icp, open3d-rgbd, trajectory, host-drift, ground-truth
  keyframes:               # only keyframes are mapped
    min_translation: 0.10  # metres
    min_rotation_deg: 10.0
mode: joint                # joint (GOM), no-prior, prior-icp, ... (gom_graph.mapping.modes)
prior:
  name: bundled            # registry.PRIORS: bundled, shap-e
  prompts: {}              # category -> text prompt (default: the category name)
  options: {}
output:
  recording: true          # write recording.rrd (rerun)
  view_crops: 3            # input-view crops per object, for `gom-graph report`
  ground_truth_meshes: true
evaluation:
  enabled: true
  num_samples: 5000
  fscore_tau: 0.05         # metres
  max_match_distance: 0.5  # metres between box centres for a ground-truth match
masks:                     # gom_graph.masks: the keyframes' instance masks
  source: auto             # auto (dataset masks where they exist, else geometric), dataset, geometric, folder
  folder: null             # the folder source: instance PNGs + labels.json (docs/formats.md)
  prompt: null             # null: labels, else the prior's choice; auto: the prior's choice; or one text prompt
floor:                     # the floor under the objects, for the boxes' initialisation
  estimate: true           # fit it to the keyframes (unless mapper.icp.floor_z is set)
  contact: 0.5             # metres: boxes whose bottom is this close extend down to it
  walls: false             # true: also give the ICP yaw hypotheses square to the walls (mapper.icp.room_yaw)
input:
  min_mask_pixels: 50      # smaller instance masks are dropped (logged)
  min_views: 2             # objects seen in fewer frames are skipped (logged)
  min_valid_depth_fraction: 0.05
  max_bad_frame_fraction: 0.5
