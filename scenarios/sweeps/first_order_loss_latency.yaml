# Formation and speed error of the first-order law (undirected triangle) against i.i.d. beacon loss and
# latency, three seeds each: `dualbeacon sweep scenarios/sweeps/first_order_loss_latency.yaml --out DIR`
# (DIR/runs.csv, DIR/figures/). docs/networks.md has the four laws' figures (`dualbeacon networks`).
description: first-order law under beacon loss and latency
base: ../paper/first_order_undirected.yaml
grid:
  network.beacon_loss: [0.0, 0.05, 0.2, 0.5]
  network.latency_s: [0.0, 0.02, 0.1, 0.3]
  seed: [1, 2, 3]
