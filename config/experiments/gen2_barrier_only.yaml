# Pilot variant (issue: the dynamic shield as a real barrier): the new barrier, the contact check
# and REP 117, with the first generation's weight map and learning signal.
#   dynshield train ... --config config/sim.yaml --config config/shield.yaml \
#       --config config/train.yaml --config config/experiments/gen2_barrier_only.yaml
shield:
  w_min: 0.0            # obstacle weights in [0, w_max]: the supervisor can switch an obstacle off
train:
  r_collision: 100.0
  r_stuck: null         # stuck costs r_collision
sac:
  supervisor:
    init_alpha: 1.0
