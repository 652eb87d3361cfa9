# Nominal parameters of a small real two-wheeled balancing car: what the firmware designs on.
#
# Class of car: the common 12 V "balance car" kits (STM32 or ESP32 board, MPU-6050 IMU,
# two JGB37-520 / MG513-type geared DC motors with Hall encoders, 65-68 mm wheels,
# 2S-3S Li-ion pack), total mass about 1 kg. Values are nominal figures from such kits'
# published specifications and motor/IMU datasheets, rounded; measure your own car
# (mass on a scale, COM height by balancing on an edge, inertia by a pendulum test).
# SI units throughout. What only a simulator knows (noise, mismatch) is in
# sim_plant/truth_default.yaml.

body_mass_kg: 0.90            # chassis + board + battery (kit spec sheets: 0.8-1.1 kg)
wheel_mass_kg: 0.040          # each wheel with tyre
wheel_radius_m: 0.0335        # 67 mm wheels
wheel_inertia_kg_m2: 2.2e-5   # 0.5 m r^2 for a disc wheel
com_height_m: 0.070           # body centre of mass above the wheel axle
body_inertia_kg_m2: 1.9e-3    # pitch inertia about the COM: M (h^2 + d^2)/12, h = 0.15 m, d = 0.05 m
yaw_inertia_kg_m2: 2.1e-3     # yaw inertia of the body: M (w^2 + d^2)/12, w = 0.16 m
track_width_m: 0.160          # distance between the wheel contact points
gravity_m_s2: 9.81

motor:
  torque_max_nm: 0.40         # per wheel at the output shaft (JGB37-520 1:30 class, current-limited)
  current_lag_s: 0.002        # first-order torque (current) lag: L/R of a small brushed motor
  friction_nm_s_rad: 0.0015   # viscous friction of gearbox + tyre, per wheel

imu:
  height_m: 0.050             # IMU above the axle

encoder:
  counts_per_rev: 1560        # 13-pole Hall x 30:1 gearbox x 4 (quadrature)
