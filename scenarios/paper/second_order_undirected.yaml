# Paper section 3.4 / 4.4: second-order formation, undirected graph A-B, B-C, A-C, all hear the reference.
name: second_order_undirected
duration: 40.0
seed: 1
rates: {control_hz: 200, plant_hz: 1000, beacon_hz: 50}
observer: second_order
gains: {k: 3.0, k_b: 1.0, gamma: 1.0}
# The paper has this formation hold by t = 6 s: that needs more of the car's agility than the
# defaults (a_max 0.5 m/s^2, j_max 1.5 m/s^3). With these limits the pitch peaks near 0.32 rad.
limits: {a_max_m_s2: 0.8, j_max_m_s3: 2.5}
topology:
  directed: false
  edges: [[A, B], [B, C], [A, C]]
  reference_to: [A, B, C]
robots:
  - {id: A, offset: 0.0, x0: 0.0}
  - {id: B, offset: 4.0, x0: 0.5}
  - {id: C, offset: 2.0, x0: 1.0}
reference:
  x0: -1.5      # x_r(0) = mean(x_i(0) - Delta_i): the reference starts at the fleet's centroid (docs/paper.md)
  velocity: [[0.0, 0.5], [20.0, -0.5]]
