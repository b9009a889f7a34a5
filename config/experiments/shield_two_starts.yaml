# Solver experiment (docs/results.md): the dynamic shield from two initial guesses only, the warm
# start and the task action held, with no polish rounds, instead of the multi-start default.
#   dynshield train ... --config config/sim.yaml --config config/shield.yaml \
#       --config config/train.yaml --config config/experiments/shield_two_starts.yaml
shield:
  n_starts: 2
  n_polish: 0
