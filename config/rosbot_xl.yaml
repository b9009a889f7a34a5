# Real-robot profile: Husarion ROSbot XL on ROS 2 Jazzy, realtime at 5 Hz.
# A ROS 2 parameters file for every dynshield node:
#   ros2 run dynshield_ros shield_node --ros-args --params-file config/rosbot_xl.yaml
# Check it with `dynshield preflight --profile config/rosbot_xl.yaml` before the robot moves.
/**:
  ros__parameters:
    use_sim_time: false
    # Jazzy's diff-drive controller takes TwistStamped on /cmd_vel
    cmd_vel_stamped: true
    # a_prev is what the shield last commanded (the tracker's twist is noisy); no /cmd_vel within
    # cmd_vel_timeout_s (start-up, the shield restarted) reads as a_prev = 0
    prev_action_source: cmd_vel
    topics:
      scan: /scan                 # the ROSbot XL's lidar driver (RPLIDAR S1/S2/S3); if the lidar sees
                                  # the robot's own body or antenna, use a laser_filters box filter's output
      odom: /odometry/filtered    # robot_localization EKF; use the tracker's odometry topic if one is fitted
      goal: /goal_pose            # RViz "2D Goal Pose" or any PoseStamped in the odom frame
      cmd_vel: /cmd_vel
    # The RPLIDAR's 0° points to the cable side, i.e. backwards on the ROSbot XL mount; the scan
    # adapter rotates every beam by this yaw into base_link. Verify with an object in front.
    lidar_yaw_offset_rad: 3.14159
    # the lidar's position (x, y) in base_link [m]: the laser joint's origin in your URDF. Each
    # return is re-centred on base_link (the shield keeps radius_m from the robot's centre, and the
    # policies were trained with the lidar there). Measure it on your robot; write floats (0.0, not 0).
    lidar_offset_xy_m: [0.0, 0.0]
    # the frame that yaw and position are for: a /scan stamped in another frame stops the robot (empty: any).
    # Set it to your lidar driver's frame_id once checked (preflight prints what it receives).
    frames:
      scan: ""
    # input freshness on a real robot: the lidar runs at 10 Hz (the task node uses every other scan:
    # the loop runs at the trained 5 Hz), the EKF at 20+ Hz
    scan_timeout_s: 0.3
    odom_timeout_s: 0.3
    robot:
      radius_m: 0.24              # ROSbot XL footprint 332 × 325 mm, with margin
      v_min_mps: 0.0
      v_max_mps: 0.5              # as trained (the robot can do 0.8)
      omega_max_radps: 1.0        # as trained (the robot can do 3.14)
      dt_s: 0.2
    lidar:
      n_beams: 100                # the adapted scan, as trained; the raw scan has ~720–920 beams
      range_min_m: 0.1
      range_max_m: 5.0            # as trained; farther returns read as 5 m
      n_sectors: 4
    world:
      arena_size_m: 9.0           # only scales the goal distance in the task observation (as trained)

shield:
  ros__parameters:
    mode: dynamic
    # a scan stamped more than this from the shield's clock stops the robot (a frozen lidar driver
    # repeating its last scan, a replay, unsynchronised clocks); preflight prints the stamps' age
    scan_stamp_max_age_s: 0.5
    shield:
      # hard floor beyond the paper: a dynamic plan whose predicted gap to an obstacle falls below
      # 5 cm is replaced by the tuned shield's plan, or a stop (counted on /diagnostics)
      min_clearance_m: 0.05
      # and check the first action against every return of the scan, not only each sector's nearest
      check_scan_returns: true

task_policy:
  ros__parameters:
    # stop within world.goal_tolerance_m (0.3 m) of the goal; in training the goal was moved on instead
    stop_at_goal: true

supervisor:
  ros__parameters:
    # low-pass α on the supervisor's weights; 0 as trained. 0.8 cut the left-right turn reversals of
    # the shipped env1 policy in simulation to about a fifth (the 100k one's: a sixth; docs/results.md), at the cost of a slower reaction to a
    # new obstacle; try it with the e-stop at hand.
    shield:
      weight_smoothing: 0.0
