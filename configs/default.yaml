# The default embedded config: every value here equals the built-in default (the paper's
# numbers and the project's settled readings of it); copy and edit, or override on the command
# line: `rfusion train --config configs/default.yaml world.n_objects=20`.
# `rfusion config --keys` lists every key with its range and help.
world:
  n_slots: 35          # object slots in the one MJX model; inactive slots are parked
  n_objects: 35        # §6.2: 35 objects per training scene
  min_piles: 0         # §6.2: 0-3 piles
  max_piles: 3
  workspace_m: [0.7, 1.0, 0.3]   # §7
rf:
  delta_m: 0.035       # δ: p90 of |round-trip error| (§3 footnote 1)
  snr_threshold_db: 3.0
fusion:
  n_clusters: 4        # footnote 2
  stop_move_m: 0.04    # §8.2: (4 cm, 2x)
  stop_consecutive: 2
env:
  zeta: 5.0            # §4.2 footnote 5
  beta: 1.0
  eta: 0.1
train:
  gamma: 0.9           # §6.3
