# The small default run: the README's main job, a few minutes on a 2-core laptop CPU.
# It builds 48 + 16 scenes, trains 6144 env steps and evaluates 128 episodes; a second run hits
# the persistent compilation cache, and train.bank=runs/default/bank-train.npz reuses scenes.
# `rfusion train --config configs/train/default.yaml` (add `--resume` to continue a killed run).
# Every key of `train` is listed with a comment; `rfusion config --keys` prints their ranges.
base: ../default.yaml
world:
  n_scenes: 48           # training scenes built into the run folder (§6.2 uses 200: ~3 min here)
train:
  algo: dqn              # the learner: dqn (replay + target network) or pqn (Q(λ) rollouts, LayerNorm)
  n_envs: 16             # parallel envs (vmapped; sharded over train.n_devices)
  total_steps: 6144      # env steps in total (all envs): 384 vectorized steps (paper: 11000)
  chunk_steps: 768       # env steps per jitted chunk: one log line and checkpoint each
  buffer_size: 6144      # replay capacity in transitions (384 rows of 16 envs): keeps all
  min_buffer: 768        # transitions stored before learning starts
  batch_size: 128        # §6.3: minibatch 128
  updates_per_step: 1    # gradient updates per vectorized env step (replay ratio 128/16 = 8)
  lr: 0.001              # Adam step size
  gamma: 0.9             # §6.3: discount 0.9
  travel_cost: -1.0      # training reward's cost per metre; <0: env.beta (the env and the eval keep env.beta)
  eps_start: 1.0         # ε-greedy: start fully random
  eps_end: 0.05          # ε after the decay
  eps_decay_frac: 0.5    # ε decays linearly over the first half of training
  target_period: 100     # gradient updates between target-network syncs
  hidden: [256, 256]     # Q-network MLP widths
  double_dqn: true       # double-DQN targets (online argmax, target value)
  max_grad_norm: 10.0    # gradient clipping by global norm
  n_seeds: 1             # agents trained at once (vmapped over seeds)
  seed: 0                # base seed: agent i uses fold_in(PRNGKey(seed), i)
  feature_mask: all      # features the policy sees: all, or rf_only (RL-no-vision ablation)
  n_devices: 1           # devices the envs are sharded over (0: all local devices)
  checkpoint_every: 1    # chunks between checkpoints
  eval_episodes: 128     # greedy episodes on held-out scenes at the end of the run
  bank: ""               # training pile bank (.npz from `rfusion scenes`); empty: build one
  eval_bank: ""          # held-out §7 pile bank; empty: build train.eval_scenes scenes
  eval_scenes: 16        # held-out scenes built when eval_bank is empty
  reset_frac: 0.25       # at most 25% of envs start a new scene per step (BatchedAutoReset)
  out_dir: runs/default  # run folder: config, metrics.jsonl, checkpoints, curves.png, policy
  init_policy: ""        # policy .npz whose Q-network starts training (fine-tuning); empty: random
  max_wall_s: 0          # stop (checkpoint + exported policy) after this many seconds; 0: no limit
  tensorboard: true      # TensorBoard scalars of every metrics line in out_dir/tb/ (no dependency)
  teacher_frac: 0.0      # share of ε-exploratory actions from the geometry planner (rfusion_jax/planner)
  teacher_lam: 0.05      # the planner's λ: m of predicted σ per m of travel
  teacher_togo: 0.0      # the planner also charges λ · this · the last leg left to the grasp point
  teacher_pvalid: false  # the planner ranks moves by expected cost under its tag-read model
  teacher_margin_w: 0.0  # weight of the large-margin loss toward the planner's action (DQfD); 0: off
  teacher_margin: 0.8    # that loss's margin (reward units)
  teacher_margin_decay: 0.0  # PQN: the margin weight falls to 0 over this fraction of training; 0: constant
  layer_norm: false      # PQN: LayerNorm before each hidden ReLU
  rollout_steps: 16      # PQN: vectorized steps per rollout (the Q(λ) horizon)
  lam: 0.65              # PQN: λ of the Q(λ) targets (0: one-step, 1: Monte Carlo)
  epochs: 2              # PQN: passes over each rollout in minibatches of batch_size
  lr_decay: 0.0          # PQN: lr falls linearly by this fraction over training; 0: constant
