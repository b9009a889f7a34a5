# Simulated ROSbot XL, its lidar and the PyBullet arena (DESIGN §5). SI units.
robot:
  radius_m: 0.22          # footprint radius for collisions and the shield
  v_min_mps: 0.0
  v_max_mps: 0.5          # ROSbot XL can do 0.8
  omega_max_radps: 1.0    # ROSbot XL can do 3.14
  dt_s: 0.2               # 5 Hz control
lidar:
  n_beams: 100
  range_min_m: 0.1
  range_max_m: 5.0
  n_sectors: 4            # M
  noise_std_m: 0.0
  dropout_prob: 0.0
  height_m: 0.2
world:
  env: env1               # env1 | env2 | env3
  arena_size_m: 9.0
  goal_tolerance_m: 0.3
  max_steps: 500
  stuck_steps: 30
  stuck_motion_m: 0.01
  pillar_radius_m: [0.15, 0.35]
  wall_length_m: [0.8, 1.6]
  wall_thickness_m: 0.1
  obstacle_height_m: 0.5
  clearance_m: 0.3
  min_goal_distance_m: 1.5
