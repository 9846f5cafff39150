world:
  n_slots: 35
  n_objects: 35
  min_piles: 0
  max_piles: 3
  workspace_m:
  - 0.7
  - 1.0
  - 0.3
  workspace_center_xy_m:
  - 0.55
  - 0.0
  table_height_m: 0.0
  pile_radius_m: 0.08
  drop_height_m:
  - 0.08
  - 0.35
  size_scale:
  - 0.8
  - 1.2
  density_kg_m3:
  - 150.0
  - 700.0
  timestep_s: 0.004
  contact_timeconst_s: 0.01
  settle_steps: 800
  settle_check_every: 50
  rest_speed_m_s: 0.03
  solver_iterations: 4
  ls_iterations: 4
  max_geom_pairs: 64
  max_contact_points: 128
  mjx_convex_collision: exact
  backend: mujoco_c
  batch_size: 256
  n_scenes: 200
  seed: 0
  damping_tau_lin_s: 1.0
  damping_tau_ang_s: 0.15
  object_types:
  - all
  object_geoms: mesh
  eval_distractors:
  - 5
  - 15
  nlos_views:
  - 4
  - 5
  nlos_retries: 20
tool:
  camera_offset_m:
  - 0.0
  - 0.06
  - 0.0
  tx_offset_m:
  - 0.05
  - -0.04
  - 0.0
  rx_offset_m:
  - -0.05
  - -0.04
  - 0.0
  antenna_axis:
  - 1.0
  - 0.0
  - 0.0
  height_range_m:
  - 0.35
  - 0.65
camera:
  width: 80
  height: 48
  fov_h_deg: 65.0
  fov_v_deg: 40.0
  min_range_m: 0.16
  max_range_m: 3.0
  noise: true
  noise_z2_coef: 0.0012
  grazing_cos: 0.15
  edge_dropout: 0.3
  cast: auto
rf:
  delta_m: 0.035
  noise_sigma_m: 0.01259
  outlier_rate: 0.2128
  outlier_halfwidth_m: 0.06361
  calibration_file: ''
  tx_power_dbm: 0.0
  snr_ref_db: 7.5
  ref_range_m: 0.65
  path_loss_exp: 2.0
  polarization_legs: 2
  occlusion_db_per_obj: 0.3
  snr_threshold_db: 3.0
  fidelity: 1
  band_mhz:
  - 950.0
  - 1200.0
  radio_band_mhz:
  - 47.0
  - 6000.0
  hop_step_mhz: 27.0
  low_hops_more_than: 5
  max_repeats: 4
  multipath_taps: 3
  multipath_excess_m:
  - 0.05
  - 1.5
  multipath_rel_amp:
  - 0.00127
  - 0.127
  integration_gain_db: 20.0
  hop_snr_jitter_db: 2.0
  min_good_hops: 3
  max_range_m: 4.0
  range_grid_m: 0.02
  refine_iters: 3
fusion:
  ring_tol_m: 0.06
  ring_tol_wide_m: 0.2
  keep_prob: 0.99
  max_disagree: -1
  unseen_height_m: 1.0
  carve_margin_m: 0.01
  dop_cap: 30.0
  stop_same_point_m: 0.01
  keep_frac: 0.4
  voxel_m: 0.02
  n_clusters: 4
  kmeans_iters: 8
  kmeans_points: 1024
  irls_iters: 10
  huber_m: 0.02
  outlier_m: 0.05
  stop_move_m: 0.04
  stop_consecutive: 2
  stop_min_points: 3
  stop_min_valid: 6
  stop_max_sigma_m: 0.02
env:
  action_extent_m:
  - 0.4
  - 0.6
  - 0.05
  action_counts:
  - 5
  - 5
  - 3
  max_vantage_points: 13
  zeta: 5.0
  beta: 1.0
  eta: 0.1
  grasp_tol_m: 0.05
  pile_clearance_m: 0.2
  pregrasp_height_m: 0.15
  rotation_step_deg: 30.0
  max_rotations: 6
  reach: box
  rf_only: false
  stop_features: false
  valid_features: true
  dop_features: true
train:
  n_envs: 4096
  total_steps: 60000000
  chunk_steps: 262144
  buffer_size: 1048576
  min_buffer: 65536
  batch_size: 4096
  lr: 0.0003
  gamma: 0.9
  eps_start: 0.05
  eps_end: 0.05
  eps_decay_frac: 0.1
  target_period: 200
  updates_per_step: 8
  hidden:
  - 256
  - 256
  double_dqn: true
  n_seeds: 1
  seed: 0
  feature_mask: all
  out_dir: runs/dop-h200
  n_devices: 0
  max_grad_norm: 10.0
  checkpoint_every: 1000
  eval_episodes: 1024
  bank: banks/train-200.npz
  eval_bank: banks/train-eval-64.npz
  eval_scenes: 64
  teacher_frac: 1.0
  teacher_lam: 0.05
  teacher_togo: 2.0
  teacher_pvalid: true
  teacher_margin_w: 2.0
  teacher_margin: 0.5
  init_policy: policies/dop-h200/stage1/policy.npz
  max_wall_s: 220.0
  reset_frac: 0.25
eval:
  n_trials: 1000
  seed: 1
  policy: ''
  out_dir: reports/latest
  array_span_xy_m:
  - 0.4
  - 0.55
  array_height_m: 0.5
  experiments:
  - fig8
  - fig9
  - fig10
  - fig11
  - fig12
  - fig13
  - fig14
  - table1
  - table2
  policy_rf_only: ''
  bank: ''
  n_scenes: 200
  batch_size: 256
  square_m: 0.6
  square_reading: diagonal
  stop_moves_cm:
  - 1.0
  - 4.0
  - 6.0
  stop_counts:
  - 2
  - 3
  fig10_errors_cm:
  - 1.0
  - 2.0
  - 4.0
  - 8.0
  table1_angles_deg:
  - 0.0
  - 30.0
  - 60.0
  - 90.0
  - 120.0
  - 150.0
  mask_radius_m: 0.05
  finger_half_open_m: 0.04
  grasp_clearance_m: 0.02
  grasp_flat_m: 0.02
  grasp_fail_min: 0.05
  grasp_fail_max: 0.3
  grasp_fail_power: 1.0
  abort_after: 3
  max_picks: 15
  relocalize_check: range
  check_tol_m: 0.06
  max_relocalizations: 3
  moved_tol_m: 0.02
  resume: true
  replot: false
schema_version: 1
