# Training (paper §3–§4, DESIGN §6). Every run records the full resolved config in its run folder.
train:
  start_steps: 2000             # uniform random actions of both agents before the policies act
  update_after: 1000            # first gradient step after this many env steps
  task_updates_per_step: 1
  supervisor_updates_per_step: 2  # the supervisor trains more often than the task agent
  buffer_size: 300000           # per agent
  collision_copies: 3           # supervisor: each collision/stuck sample stored 3 times
  r_goal: 10.0                  # task reward for a reached goal
  # Supervisor penalties. Soft-value scale: per step it pays -min_dist*|a_RL - a_MPC|^2 (scaled
  # actions, ~0.1-1) plus the entropy term -alpha*log(pi) (log pi ~ 5-7 at the target entropy -6);
  # over the 1/(1-gamma) = 100-step horizon that is ~-100 to -500, so a one-off -100 made ending an
  # episode attractive. 1000 dominates it; stuck costs half (safety before progress, both >> per step).
  r_collision: 1000.0           # supervisor penalty on collision (the paper's r_collision; 100 in generation 1)
  r_stuck: 500.0                # supervisor penalty when stuck (null: r_collision)
  supervisor_goal_reward: 10.0  # ours_goal ablation only: supervisor reward for a reached goal
  cost_collision: 1.0           # constrained baselines: cost of a collision
  metrics_every: 1000
  checkpoint_every: 10000       # env steps between checkpoints (a fresh run also checkpoints at step 0)
  checkpoint_every_s: 600       # and whenever this many wall seconds passed since the last one (0: never);
                                # `dynshield train` also checkpoints on Ctrl-C (SIGINT) and SIGTERM
  torch_threads: 1              # per run; two runs share a 2-core machine
  device: cpu                   # networks and replay buffers: cpu, cuda or auto (cuda if present); only cpu
                                # reproduces the committed (CPU) runs bit for bit
sac:
  common:                       # every agent
    hidden: [256, 256]
    batch_size: 256
    lr: 0.0003
    gamma: 0.99
    tau: 0.005
  task: {}
  supervisor:                   # annealed learning rates (paper §4)
    init_alpha: 0.1             # initial entropy temperature (1.0 in generation 1); autotuned after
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
