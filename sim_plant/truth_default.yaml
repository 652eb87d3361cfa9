# What only a simulator knows of a car: its sensors' noise and bias, the motors' mismatch and
# the angle past which it is down. The plant's car is the nominal car (base/car_default.yaml,
# with the scenario's car: block) plus these, with the scenario's truth: block on top.

motor:
  gain_mismatch: 0.03         # right motor is this fraction stronger than commanded (yaw disturbance)

imu:
  gyro_noise_rad_s: 0.002     # per sample, MPU-6050 with 98 Hz DLPF (0.005 deg/s/sqrt(Hz) datasheet)
  gyro_bias_rad_s: 0.010      # bias drawn uniformly in +/- this per axis and car (after factory trim)
  accel_noise_m_s2: 0.04      # per sample (400 ug/sqrt(Hz) datasheet, ~100 Hz bandwidth)

fall_pitch_rad: 1.2           # past this the car is down and stays down
