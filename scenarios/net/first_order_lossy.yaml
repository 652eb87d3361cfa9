# The paper's first-order undirected scenario (figure 1) over a lossy, late network: 5 % bursty beacon
# loss, 20-30 ms latency, one link down for 2 s, and the remote reaching one car at a time
# (docs/networks.md).
name: first_order_lossy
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
  x0: -1.5
  velocity: [[0.0, 0.5], [20.0, -0.5]]
network:
  beacon_loss: 0.05
  loss_burst_s: 0.06
  latency_s: 0.02
  jitter_s: 0.01
  links: [{from: A, to: C, beacon_loss: 0.2}]
  outages: [[A, B, 5.0, 7.0]]
remote: {mode: one_at_a_time, dwell_s: [2.0, 5.0]}
