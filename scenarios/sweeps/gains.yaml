# The consensus gain k against the seed, in the paper's first-order formation: one row a run.
#   dualbeacon sweep scenarios/sweeps/gains.yaml --out runs/sweep
base: ../paper/first_order_undirected.yaml
grid:
  gains.k: [0.25, 0.5, 1.0, 2.0, 4.0]
  seed: [0, 1, 2]
