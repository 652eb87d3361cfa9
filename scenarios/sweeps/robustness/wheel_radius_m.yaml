# The robustness map (dualbeacon robustness): the plant's wheel_radius_m at
# 0.95, 0.97, 0.98, 0.99, 1, 1.01, 1.02, 1.03, 1.05 x the model's 0.0335; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth wheel_radius_m around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.wheel_radius_m: [0.031825, 0.032495, 0.03283, 0.033165, 0.0335, 0.033835, 0.03417, 0.034505, 0.035175]
