# Paper section 3.1 / 4.1, eq. 11: B synchronises its position with A; A tracks the reference.
# The reference ramps at 0.5 m/s and then stops, so B's pure position consensus can settle
# (eq. 11 lags a moving leader by v / k_B; see docs/paper.md).
name: position_sync
duration: 30.0
seed: 1
rates: {control_hz: 200, plant_hz: 1000, beacon_hz: 50}
observer: position_sync
gains: {k_B: 1.0}
topology:
  directed: false
  edges: [[A, B]]
  reference_to: [A]
robots:
  - {id: A, offset: 0.0, x0: 0.0}
  - {id: B, offset: 0.0, x0: 0.5}
reference:
  velocity: [[0.0, 0.5], [15.0, 0.0]]
