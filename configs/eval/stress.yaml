# The stress suite (issue 44, docs/stress.md): `rfusion eval --config configs/eval/stress.yaml`
# on one GPU (the shipped policy; or eval.policy=RUN). Each cell perturbs the simulated world
# only (truth.*, world and scene keys); the policy, fusion, stop rule, validity model and
# planner keep the calibration of configs/default.yaml. Per cell: RFusion, the 9-point array
# and the planner on the same trials, localized and retrieved.
# Writes reports/stress/: REPORT.md, stress_grid.png, summary.json (every cell's figures, each
# target's pass/fail, all_pass), results.npz; each cell's runs are cached in cells/NAME/, so
# a cut run resumes where it stopped (eval.resume).
base: paper.yaml
eval:
  experiments: [stress]   # the stress suite runs alone
  n_trials: 400           # trials per cell and scenario type (the committed report: ≥ 400)
  out_dir: reports/stress
  bank: ""                # the §7 bank; empty: build eval.n_scenes into out_dir once
                          # (eval.bank=reports/paper/bank-eval.npz reuses the paper suite's)
  policy_rf_only: ""      # not run here
  planner_lams: [0.05]    # the planner's row: the two-move pvalid planner at λ 0.05 ...
  planner_togo: 2.0       # ... with the last leg weighted 2
  # "NAME KEY=VALUE ...": one perturbation each; a value holds no spaces (or is quoted).
  # rf_sigma_x2 has its own worst-axis p90 limit (6 cm; stress.P90_MAX_CM_BY_CELL).
  stress_cells:
    - nominal                                           # the calibrated world itself
    - rf_sigma_x0.5 truth.rf_sigma_scale=[0.5,0.5]       # RF core σ × 0.5
    - rf_sigma_x1.5 truth.rf_sigma_scale=[1.5,1.5]       # × 1.5
    - rf_sigma_x2 truth.rf_sigma_scale=[2.0,2.0]         # × 2
    - outliers_5pct truth.outlier_frac=[0.05,0.05]       # outlier rate 5 %
    - outliers_35pct truth.outlier_frac=[0.35,0.35]      # 35 %
    - outlier_width_15cm truth.outlier_halfwidth_m=[0.15,0.15]  # outliers over ±15 cm
    - outlier_width_25cm truth.outlier_halfwidth_m=[0.25,0.25]  # ±25 cm
    - snr_minus3db truth.snr_offset_db=[-3.0,-3.0]       # the world's SNR threshold −3 dB
    - snr_plus3db truth.snr_offset_db=[3.0,3.0]          # +3 dB
    - rf_channel_model truth.rf_fidelity=2               # the channel-level RF model as the world
    - depth_noise_x3 truth.depth_noise_scale=[3.0,3.0]   # depth noise × 3
    - camera_pos_1cm truth.camera_pos_err_m=[0.01,0.01]  # camera position off by 1 cm
    - camera_rot_2deg truth.camera_rot_err_deg=[2.0,2.0] # camera rotation off by 2°
    - antenna_pos_1cm truth.antenna_pos_err_m=[0.01,0.01]  # each antenna off by 1 cm
    - tag_standoff_2cm truth.tag_standoff_m=[0.02,0.02]  # the tag 2 cm off its item's surface
    - tilted_45deg eval.target_min_tilt_deg=45           # only targets tilted ≥ 45°
    - crowded_35_in_3 world.eval_distractors=[34,34] eval.scene_piles=3  # 35 objects, 3 piles
