# Pilot variant: the chosen design without the barrier's margin (gap measured from the footprint).
shield:
  barrier_margin_m: 0.0
