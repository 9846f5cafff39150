# GPU-scale training: thousands of envs per step on one accelerator (or sharded over all local
# GPUs: train.n_devices 0). The replay ratio (gradient samples per env step) is kept near the
# laptop default's by taking larger batches and several updates per vectorized step.
# Run: `rfusion train --config configs/train/gpu.yaml`
base: ../default.yaml
train:
  n_envs: 4096            # parallel envs (must divide over train.n_devices)
  total_steps: 4194304    # env steps in total: 1024 vectorized steps of 4096 envs
  chunk_steps: 262144     # 64 vectorized steps per jitted chunk (log line, checkpoint)
  buffer_size: 1048576    # replay capacity: 256 rows of 4096 envs
  min_buffer: 65536       # 16 rows before learning starts
  batch_size: 4096        # minibatch per gradient update
  updates_per_step: 4     # gradient updates per vectorized env step: replay ratio ≈ 4
  lr: 0.0005              # Adam step size (larger batch, smoother gradients)
  gamma: 0.9              # §6.3: discount 0.9
  eps_start: 1.0          # ε-greedy start
  eps_end: 0.05           # ε-greedy end
  eps_decay_frac: 0.4     # ε decays over the first 40% of training
  target_period: 200      # gradient updates between target-network syncs
  hidden: [256, 256]      # Q-network MLP widths
  double_dqn: true        # double-DQN targets
  max_grad_norm: 10.0     # gradient clipping by global norm
  n_seeds: 1              # agents trained at once (vmapped); sweeps raise this
  seed: 0                 # base seed: agent i uses fold_in(PRNGKey(seed), i)
  n_devices: 0            # 0: shard the envs over all local devices
  checkpoint_every: 4     # chunks between checkpoints
  eval_episodes: 1024     # greedy episodes on held-out scenes at the end
  bank: ""                # training pile bank (.npz from `rfusion scenes`); empty: build world.n_scenes
  eval_bank: ""           # held-out §7 pile bank; empty: build train.eval_scenes scenes
  eval_scenes: 64         # held-out scenes built when eval_bank is empty
  reset_frac: 0.25        # at most 25% of envs start a new scene per step (BatchedAutoReset)
  out_dir: runs/gpu       # run folder
