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
  stop_sigma: calibrated     # the stop rule's σ: calibrated (rf.noise_sigma_m) or online (residuals)
  noise_prior_ranges: 4.0    # the online σ's prior: the calibration counts as this many ranges
env:
  zeta: 5.0            # §4.2 footnote 5
  beta: 1.0
  eta: 0.1
  noise_features: false      # feature block noise: log2(online σ / calibrated σ), its dof / T
train:
  gamma: 0.9           # §6.3
eval:
  target_min_tilt_deg: 0.0  # §7 trials only on targets tilted ≥ this from the table (deg); 0: all
  scene_piles: -1      # piles per §7 evaluation scene; −1: each scenario type's own (0,1,1,2,2)
  stress_cells: []     # the stress suite's cells: configs/eval/stress.yaml, docs/stress.md
# The world's true parameters, apart from the calibration above (rf, tool, camera, fusion: what
# the system believes). Each is a range [lo, hi] drawn uniformly per episode; lo == hi is a fixed
# world; these defaults are the calibration itself. See docs/calibration.md.
truth:
  rf_sigma_scale: [1.0, 1.0]        # the world's core ranging σ = rf.noise_sigma_m × this
  outlier_frac: [-1.0, -1.0]        # the world's outlier rate; −1: the calibrated rf.outlier_rate
  outlier_halfwidth_m: [-1.0, -1.0] # the outliers' half-width (m); −1: rf.outlier_halfwidth_m
  snr_offset_db: [0.0, 0.0]         # the world's SNR threshold = rf.snr_threshold_db + this (dB)
  depth_noise_scale: [1.0, 1.0]     # the depth camera's noise × this
  camera_pos_err_m: [0.0, 0.0]      # the camera's true position is off by this (m), direction drawn
  camera_rot_err_deg: [0.0, 0.0]    # the camera's true orientation is off by this angle (deg)
  antenna_pos_err_m: [0.0, 0.0]     # each antenna's true position is off by this (m)
  tag_standoff_m: [0.0, 0.0]        # the tag sits this far off its item's surface (m)
  rf_fidelity: -1                   # the world's RF model level (1, 2); −1: rf.fidelity
