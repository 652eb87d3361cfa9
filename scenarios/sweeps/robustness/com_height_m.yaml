# The robustness map (dualbeacon robustness): the plant's com_height_m at
# 0.25, 0.5, 0.7, 0.85, 1, 1.2, 1.5, 1.75, 2 x the model's 0.07; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth com_height_m around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.com_height_m: [0.0175, 0.035, 0.049, 0.0595, 0.07, 0.084, 0.105, 0.1225, 0.14]
