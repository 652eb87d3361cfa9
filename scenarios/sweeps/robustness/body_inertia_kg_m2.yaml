# The robustness map (dualbeacon robustness): the plant's body_inertia_kg_m2 at
# 0.25, 0.5, 0.7, 0.85, 1, 1.4, 2, 3, 4, 8 x the model's 0.0019; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth body_inertia_kg_m2 around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.body_inertia_kg_m2: [0.000475, 0.00095, 0.00133, 0.001615, 0.0019, 0.00266, 0.0038, 0.0057, 0.0076, 0.0152]
