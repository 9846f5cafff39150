# The action grid (env.action_counts) × the number of parallel envs: both change shapes, so
# each of the 4 points is its own job (locally one after another, or one Ray task each);
# the 3 seeds of a point are vmapped in its program.
# `rfusion sweep configs/sweep/action_grid.yaml --ray auto`
base: ../train/default.yaml       # base config, relative to this file
out_dir: runs/sweeps/action_grid
mode: grid
seeds: 3                          # seeds per point (vmapped)
rank_by: eval.success_mean
rank_mode: max
params:
  env.action_counts: [[5, 5, 3], [3, 3, 3]]   # 75 vs 27 actions (Q-network output width)
  train.n_envs: [32, 64]                      # parallel envs (env batch, replay rows)
