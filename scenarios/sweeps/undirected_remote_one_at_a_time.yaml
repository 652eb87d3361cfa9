# The paper's experiment: the remote reaches one car at a time, over a lossy, late network; first- and
# second-order laws on the undirected triangle, over the remote's dwell and three seeds.
description: the remote on one car at a time, 5 % loss, 20 ms latency
base: ../paper/first_order_undirected.yaml
grid:
  observer: [first_order, second_order]
  remote.mode: [one_at_a_time]
  remote.dwell_s: [[0.5, 1.0], [2.0, 5.0], [10.0, 20.0]]
  network.beacon_loss: [0.05]
  network.latency_s: [0.02]
  seed: [1, 2, 3]
