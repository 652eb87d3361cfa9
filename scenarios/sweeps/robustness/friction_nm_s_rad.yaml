# The robustness map (dualbeacon robustness): the plant's motor.friction_nm_s_rad at
# 0, 1, 3, 5, 10, 30 x the model's 0.0015; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth motor.friction_nm_s_rad around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.motor.friction_nm_s_rad: [0, 0.0015, 0.0045, 0.0075, 0.015, 0.045]
