# The robustness map (dualbeacon robustness): the plant's body_mass_kg at
# 0.25, 0.5, 0.7, 0.85, 1, 1.2, 1.5, 2, 3, 4 x the model's 0.9; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth body_mass_kg around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.body_mass_kg: [0.225, 0.45, 0.63, 0.765, 0.9, 1.08, 1.35, 1.8, 2.7, 3.6]
