# Learning rate × ε decay × network width on the default training run, 2 seeds per point.
# `rfusion sweep configs/sweep/lr_width.yaml` (add `--ray local` or `--ray ADDRESS` for Ray;
# `--dry-run` lists the variants and jobs). train.lr, train.eps_decay_frac and the seed are
# trainer data: each width's 12 variants train as one jitted program; the two widths change
# the network's shapes, so they are two jobs. Rerunning skips finished variants.
base: ../train/default.yaml       # base config, relative to this file ("": built-in defaults)
overrides:                        # fixed values on top of the base (not swept)
  train.eval_episodes: 128        #   greedy held-out episodes per variant at the end
out_dir: runs/sweeps/lr_width     # one run folder per variant + summary.csv/.md, sweep.png
mode: grid                        # grid: every combination of the values below
seeds: 2                          # seeds per point: train.seed = base seed + 0, 1
rank_by: eval.success_mean        # rank by held-out success (or a chunk metric: return, success)
rank_mode: max                    # higher is better
final_chunks: 2                   # chunk metrics: mean of the last 2 chunks
max_vmap: 0                       # most variants in one program (0: no limit; lower on small GPUs)
ray:                              # resources of one job under --ray
  num_cpus: 1
  num_gpus: auto                  # 1 when the cluster has GPUs, else 0
params:
  train.lr: {low: 3.0e-4, high: 3.0e-3, num: 3, log: true}   # 3e-4, 9.5e-4, 3e-3
  train.eps_decay_frac: [0.3, 0.6]                            # ε schedule (vmapped)
  train.hidden: [[128, 128], [256, 256]]                      # network width (separate jobs)
