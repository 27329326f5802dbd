settings: [cluttered, arranged, click]
scenes: 6
objects: [7, 9]
detectors: [flexlog]
station:
  seed: 0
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
  camera:
    name: camera0
    width: 848
    height: 480
    focal_x: 430.0
    focal_y: 430.0
    center_x: -1.0
    center_y: -1.0
    min_depth: 0.2
    max_depth: 3.0
    mount:
      position: [0.98, 0.0, 0.62]
      target: [0.5, 0.0, 0.0]
    noise:
      enabled: true
      baseline: 0.05
      subpixel_rms: 0.08
      lateral_sigma_px: 0.0
      min_depth: 0.2
      max_depth: 3.0
      depth_unit: 0.001
      edge_threshold: 0.02
      edge_dropout: 0.6
      edge_width_px: 1
      flying_pixel_prob: 0.2
      random_dropout: 0.002
      stereo_shadow: true
      seed: 0
  robot:
    q0: [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
    gripper_width0: 0.085
    gripper_force0: 40.0
    gripper_speed: 0.1
    arm_kp: [4000.0, 4000.0, 3000.0, 500.0, 500.0, 300.0]
    arm_kd: [160.0, 160.0, 120.0, 20.0, 20.0, 12.0]
  plant:
    time_step: 0.002
    use_sampled_output_ports: true
    penetration_allowance: 0.001
    stiction_tolerance: 0.0001
    contact_model: hydroelastic_with_fallback
    discrete_contact_approximation: similar
    sap_near_rigid_threshold: 1.0
    contact_surface_representation: polygon
    adjacent_bodies_collision_filters: true
detector:
  guidance: heatmap
  log_checkpoint: ''
  heatmap_checkpoint: ''
  graspness_checkpoint: ''
  flexlog:
    region:
      radius: 0.06
      n_points: 512
      min_points: 32
      cloud_points: 131072
      max_candidates: 768
    decode:
      top_anchors: 20
      max_gamma: 1.0471975511965976
      min_score: 0.0
      depth: 0.0
      beyond_learned: 0.005
      fallback_depth: 0.01
      max_width: 0.085
      min_width: 0.005
      width_margin: 0.02
    max_regions: 48
    batch_size: 256
    nms_distance: 0.03
    nms_angle_deg: 30.0
    max_grasps: 100
    max_candidates: 2000
    collision_filter: true
    collision_stride: 2
    check_block: 64
    max_approach_deg: 180.0
    support_plane: true
    plane_threshold: 0.006
    plane_min_depth: 0.01
    plane_clearance: 0.001
    min_between: 10
    min_off_plane: 8
    workspace: []
    fallback_uniform: true
    runtime: ''
    threads: 0
  antipodal:
    n_samples: 800
    voxel: 0.004
    seed_spacing: 0.006
    cell: 0.0025
    normal_radius: 0.0025
    n_angles: 12
    tilts: [0.0, 0.55, -0.55, 1.05, -1.05]
    depths: [0.005, 0.01, 0.02]
    grip_overlap: 0.02
    min_width: 0.01
    max_width: 0.085
    width_margin: 0.003
    max_contact_angle: 0.6981317007977318
    max_approach_angle: 1.3089969389957472
    approach_weight: 0.2
    plane_threshold: 0.006
    plane_iterations: 100
    min_plane_share: 0.1
    min_object_height: 0.008
    cluster_link: 0.012
    min_cluster_voxels: 15
    workspace: []
    finger_clearance: 0.003
    palm_clearance: 0.003
    smoothing_px: 2
    smoothing_tolerance: 0.006
    min_points_between: 5
    collision_clearance: 0.002
    nms_distance: 0.03
    nms_angle: 0.5235987755982988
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
seed: 0
max_failures_in_a_row: 3
attempts_factor: 1.5
max_attempts: 0
max_scene_time: 300.0
replay: false
step: 0.25
