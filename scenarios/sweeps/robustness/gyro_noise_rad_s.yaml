# The robustness map (dualbeacon robustness): the plant's imu.gyro_noise_rad_s at
# 0, 1, 3, 10, 20, 30 x the model's 0.002; every firmware keeps the nominal car.
# A coarse grid, each run the paper's full 40 s.
description: plant truth imu.gyro_noise_rad_s around the model's value
base: ../../paper/first_order_undirected.yaml
grid:
  truth.imu.gyro_noise_rad_s: [0, 0.002, 0.006, 0.02, 0.04, 0.06]
