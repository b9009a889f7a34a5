# Pilot variant (docs/shield.md): the new barrier and weight map (w_min > 0), the first
# generation's learning signal, no margin.
shield:
  barrier_margin_m: 0.0
train:
  r_collision: 100.0
  r_stuck: null
sac:
  supervisor:
    init_alpha: 1.0
