# Paper section 3.2 / 4.2, eq. 12: B synchronises position and speed with A; A tracks the reference.
name: speed_sync
duration: 30.0
seed: 1
rates: {control_hz: 200, plant_hz: 1000, beacon_hz: 50}
observer: speed_sync
gains: {k_BX: 1.0, k_BV: 1.0}
topology:
  directed: false
  edges: [[A, B]]
  reference_to: [A]
robots:
  - {id: A, offset: 0.0, x0: 0.0}
  - {id: B, offset: 0.0, x0: 0.5}
reference:
  velocity: [[0.0, 0.5], [15.0, 0.0]]
