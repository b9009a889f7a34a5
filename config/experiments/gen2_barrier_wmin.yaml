# Pilot variant: the new barrier and weight map (w_min > 0), the first generation's learning signal.

train:
  r_collision: 100.0
  r_stuck: null
sac:
  supervisor:
    init_alpha: 1.0
