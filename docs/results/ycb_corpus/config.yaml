settings: [cluttered, arranged, click]
scenes: 6
objects: [7, 9]
station:
  objects:
    split: ycb
    count: 8
    names: []
    mesh_dir: ''
    mesh_scale: 1.0
    mesh_density: 500.0
    mesh_friction: 0.8
    mesh_masses: {}
  clutter:
    mode: cluttered
    center: [0.5, 0.0]
    extent: []
    box_size: 0.0
    drop_height: 0.05
    settle_time: 1.5
    scene_file: ''
pick:
  max_candidates: 40
  prefer_tilt_deg: 45.0
  prefer_width: 0.08
  avoid_failed_distance: 0.02
  avoid_failed_angle_deg: 30.0
  extra_depth: 0.02
  extra_depth_step: 0.005
  housing_clearance: 0.005
  pregrasp_distance: 0.08
  lift_height: 0.15
  table_band: 0.006
  sweep_min_points: 3
  drop_height: 0.3
  drop_clearance: 0.03
  carry_speed_factor: 0.35
  close_width: 0.0
  grip_force: 100.0
  open_width: 0.085
  empty_width: 0.004
  close_time: 0.9
  open_time: 1.5
  release_dwell: 0.3
  retreat_height: 0.08
  settle_time: 0.3
  approach_speed: 0.15
  max_attempts: 10
  check_contact: true
  contact_candidates: 300
  contact:
    friction: 0.5
    layer: 0.003
    band: 0.008
    cell: 0.003
    min_cells: 2
    tip_margin: 0.004
    min_spread: 0.005
    width_margin: 0.005
    density: 500.0
    voxel: 0.006
    object_radius: 0.25
    torsion_friction: 0.8
  collision:
    padding: 0.005
    edge_step: 0.05
    voxel: 0.02
    min_points_per_voxel: 3
    table_margin: 0.01
    crop:
    - [-0.35, 1.05]
    - [-0.8, 0.8]
    - [-0.05, 0.8]
    max_obstacles: 3000
    bin_margin: 0.02
    robot_margin: 0.03
    merge_boxes: true
  planner:
    planner: RRTConnect
    time_limit: 1.0
    simplify: true
    simplify_time: 0.2
    range: 0.0
    seed: 0
    interpolate_step: 0.05
    straight_line_first: true
  timing:
    speed_factor: 0.5
    v_max: [3.141592653589793, 3.141592653589793, 3.141592653589793, 3.141592653589793,
      3.141592653589793, 3.141592653589793]
    a_max: [8.0, 8.0, 8.0, 8.0, 8.0, 8.0]
    gridpt_min_nb_points: 100
    gridpt_max_err_threshold: 0.0001
    check_tolerance: 0.001
    sample_rate: 200.0
detectors: [flexlog, antipodal]
guidance: heatmap
log_checkpoint: ''
heatmap_checkpoint: ''
seed: 0
max_failures_in_a_row: 3
attempts_factor: 1.5
max_attempts: 0
max_scene_time: 300.0
replay: false
step: 0.25
