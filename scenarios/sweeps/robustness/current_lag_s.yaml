# The robustness map (dualbeacon robustness): the plant's motor.current_lag_s at
# 1, 2, 5, 10, 20, 40, 80, 160 x the model's 0.002; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth motor.current_lag_s around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.motor.current_lag_s: [0.002, 0.004, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32]
