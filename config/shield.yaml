# MPC safety shield (paper §3.2). DynamicShield takes R0 and ω_j from the supervisor each call.
shield:
  horizon: 10             # T (2 s at dt 0.2)
  r_diag: [0.01, 0.01]    # R on a_1..a_{T-1}
  dist_eps_m: 0.01        # barrier w/gap for gap >= eps, its C2 quadratic continuation below (grows through contact)
  barrier_margin_m: 0.05  # the barrier's gap is measured from radius + 0.05 m (sector points are a coarse picture of walls)
  r0_min: 0.01            # supervisor action -> R0 entries, log scale
  r0_max: 100.0
  w_min: 0.1              # supervisor action -> ω_j in [w_min, w_max]: w_min > 0, no action switches an obstacle off
  w_max: 1.0
  w_scale: linear         # linear | log
  min_clearance_m: 0.0    # optional hard floor on the dynamic plan's predicted gap (0: off; contact is always refused)
  check_scan_returns: false  # beyond the paper: also check the first action against every scan return (on for the robot)
  tuned_r0: [1.0, 1.0]    # tuned (hard-constraint) shield
  tuned_clearance_m: 0.1  # δ: centre distance >= radius + δ
  default_weights: [1.0, 1.0, 0.2, 0.2, 0.2, 0.2]
  time_budget_s: 0.05
  n_starts: 10            # dynamic shield: initial guesses of the multi-start Newton solver
  n_polish: 3             # dynamic shield: polish rounds (speed profile moved one step later/earlier)
  tuned_n_starts: 4       # tuned shield: initial guesses of the multi-start barrier method
  tuned_n_starts_inside: 8  # tuned shield: starts when an obstacle is inside the clearance
  tuned_mu0: 0.01         # tuned shield: first barrier parameter of a cold start
  tuned_mu0_warm: 0.001   # tuned shield: first barrier parameter of the warm start
  weight_smoothing: 0.0   # low-pass α on the supervisor's weights; 0: off, as trained (training requires 0);
                          # evaluate: --set shield.weight_smoothing=0.8, supervisor_node: -p shield.weight_smoothing:=0.8
