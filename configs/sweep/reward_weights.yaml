# The §4.2 reward weights ζ, β, η, drawn at random: 8 points × 2 seeds = 16 variants, all of
# them trainer data, so the whole sweep is ONE jitted program on one device. Ranked by
# held-out success: ζ/β/η change the reward's scale, so returns of different points are not
# comparable, success is. `rfusion sweep configs/sweep/reward_weights.yaml`
base: ../train/default.yaml       # base config, relative to this file
overrides:
  train.eval_episodes: 128        # greedy held-out episodes per variant at the end
out_dir: runs/sweeps/reward_weights
mode: random                      # random: `samples` points drawn from the ranges below
samples: 8                        # points drawn
sample_seed: 0                    # seed of the draws (same seed: same points)
seeds: 2                          # seeds per point
rank_by: eval.success_mean        # held-out success rate
rank_mode: max
params:
  env.zeta: {low: 2.0, high: 10.0}             # grasp reward, uniform
  env.beta: {low: 0.1, high: 3.0, log: true}   # cost per metre, log-uniform
  env.eta: {low: 0.01, high: 0.5, log: true}   # cost per vantage point, log-uniform
