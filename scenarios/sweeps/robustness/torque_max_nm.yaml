# The robustness map (dualbeacon robustness): the plant's motor.torque_max_nm at
# 0.1, 0.15, 0.25, 0.4, 0.55, 0.7, 1, 1.5 x the model's 0.4; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth motor.torque_max_nm around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.motor.torque_max_nm: [0.04, 0.06, 0.1, 0.16, 0.22, 0.28, 0.4, 0.6]
