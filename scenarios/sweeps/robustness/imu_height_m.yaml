# The robustness map (dualbeacon robustness): the plant's imu.height_m at
# 0, 0.5, 1, 2, 3, 4 x the model's 0.05; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth imu.height_m around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.imu.height_m: [0, 0.025, 0.05, 0.1, 0.15, 0.2]
