# Training (paper §3–§4, DESIGN §6). Every run records the full resolved config in its run folder.
train:
  start_steps: 2000             # uniform random actions of both agents before the policies act
  update_after: 1000            # first gradient step after this many env steps
  task_updates_per_step: 1
  supervisor_updates_per_step: 2  # the supervisor trains more often than the task agent
  buffer_size: 300000           # per agent
  collision_copies: 3           # supervisor: each collision/stuck sample stored 3 times
  r_goal: 10.0                  # task reward for a reached goal
  r_collision: 100.0            # supervisor penalty on collision or stuck
  supervisor_goal_reward: 10.0  # ours_goal ablation only: supervisor reward for a reached goal
  cost_collision: 1.0           # constrained baselines: cost of a collision
  metrics_every: 1000
  checkpoint_every: 10000
  torch_threads: 1              # per run; two runs share a 2-core machine
sac:
  common:                       # every agent
    hidden: [256, 256]
    batch_size: 256
    lr: 0.0003
    gamma: 0.99
    tau: 0.005
  task: {}
  supervisor:                   # annealed learning rates (paper §4)
    lr_schedule: linear
    lr_final_fraction: 0.1
  sac_lag:
    cost_limit: 0.1             # mean collisions per episode the Lagrangian targets
    lambda_lr: 0.01
  sac_pid:
    cost_limit: 0.1
    pid_kp: 0.05
    pid_ki: 0.01
    pid_kd: 0.05
