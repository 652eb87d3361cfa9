# Paper section 3.3 / 4.3, figure 1: first-order formation, undirected graph A-B, B-C, A-C,
# every car hears the remote-control reference (as in the paper's simulation).
name: first_order_undirected
duration: 40.0
seed: 1
rates: {control_hz: 200, plant_hz: 1000, beacon_hz: 50}
observer: first_order
gains: {k: 1.0, k_bx: 1.0, k_bv: 1.0}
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
