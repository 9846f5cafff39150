# The RFusion recipe trained under randomized worlds (issue 44, item 3; docs/calibration.md):
# each episode draws its world's true parameters uniformly from these ranges inside the jitted
# env (sensors/truth.py), while the system keeps the calibration of configs/default.yaml
# (fusion, stop rule, validity model, features). The ranges span the stress suite's cells
# (configs/eval/stress.yaml), so `rfusion eval --config configs/eval/stress.yaml
# eval.policy=runs/rfusion-randomized/policy.npz` compares it with the fixed-world recipe.
# Run: `rfusion train --config configs/train/rfusion-randomized.yaml world.backend=mujoco_c`.
base: rfusion.yaml
truth:
  rf_sigma_scale: [0.5, 2.0]        # the core ranging σ from half to twice the calibration's
  outlier_frac: [0.05, 0.35]        # outlier rate (the calibration: 21 %)
  outlier_halfwidth_m: [0.0636, 0.25]  # outlier half-width, from the calibration's to ±25 cm
  snr_offset_db: [-3.0, 3.0]        # the reader's SNR threshold ± 3 dB
  depth_noise_scale: [1.0, 3.0]     # depth noise up to ×3
  camera_pos_err_m: [0.0, 0.01]     # camera position off by up to 1 cm
  camera_rot_err_deg: [0.0, 2.0]    # camera rotation off by up to 2°
  antenna_pos_err_m: [0.0, 0.01]    # each antenna off by up to 1 cm
  tag_standoff_m: [0.0, 0.02]       # the tag up to 2 cm off its item's surface
train:
  out_dir: runs/rfusion-randomized  # run folder
