# Pilot variant of the second shield generation (docs/shield.md): the new barrier, the contact
# check and REP 117, with the first generation's weight map and learning signal, no margin.
#   dynshield train ... --config config/sim.yaml --config config/shield.yaml \
#       --config config/train.yaml --config config/experiments/gen2_barrier_only.yaml
shield:
  w_min: 0.0            # obstacle weights in [0, w_max]: the supervisor can switch an obstacle off
  barrier_margin_m: 0.0
train:
  r_collision: 100.0
  r_stuck: null         # stuck costs r_collision
sac:
  supervisor:
    init_alpha: 1.0
