# The paper's training settings (§6.3): Adam, γ = 0.9, replay buffer and minimum buffer 1500,
# batch 128, 11000 iterations. One iteration = one env step + one gradient update, so this is
# one env (the paper stepped one CoppeliaSim scene at a time). Keys the paper does not give
# (network width, ε schedule, target period, learning rate) keep the defaults, said so below.
# Run: `rfusion train --config configs/train/paper.yaml`
base: ../default.yaml
train:
  n_envs: 1              # one simulated scene at a time, as in the paper
  total_steps: 11000     # §6.3: 11000 iterations
  chunk_steps: 500       # env steps per jitted chunk (one log line / checkpoint each)
  buffer_size: 1500      # §6.3: buffer size 1500 transitions
  min_buffer: 1500       # §6.3: minimum buffer size before training 1500
  batch_size: 128        # §6.3: batch 128
  updates_per_step: 1    # one gradient update per iteration
  lr: 0.001              # Adam step size (not given in the paper; Adam's usual 1e-3)
  gamma: 0.9             # §6.3: discount 0.9
  eps_start: 1.0         # ε-greedy exploration (schedule not given in the paper)
  eps_end: 0.05
  eps_decay_frac: 0.5    # ε decays linearly over the first half of training
  target_period: 250     # gradient updates between target-network syncs (not given)
  hidden: [256, 256]     # Q-network MLP widths (not given in the paper)
  double_dqn: true       # double-DQN targets (a standard improvement over §4.2's Q-learning)
  max_grad_norm: 10.0    # gradient clipping by global norm
  n_seeds: 1             # agents trained at once (vmapped)
  seed: 0                # base seed: agent i uses fold_in(PRNGKey(seed), i)
  n_devices: 1           # one env cannot be split over devices
  checkpoint_every: 4    # chunks between checkpoints (2000 env steps)
  eval_episodes: 1000    # greedy episodes on held-out scenes at the end (§7-style scenes)
  bank: ""                # training pile bank (.npz from `rfusion scenes`); empty: build world.n_scenes
  eval_bank: ""           # held-out §7 pile bank; empty: build train.eval_scenes scenes
  eval_scenes: 32         # held-out scenes built when eval_bank is empty
  reset_frac: 1.0        # 1: AutoReset (one env: nothing to batch)
  out_dir: runs/paper    # run folder: config, metrics.jsonl, checkpoints, curves.png, policy
