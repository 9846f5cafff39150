# The RFusion recipe (issue 42): PQN from random initialization on one GPU, in one call.
# PQN (agents/pqn.py; Gallici et al., ICLR 2025): 4096 envs roll out 16 steps, Q(λ) targets
# are computed backwards over the rollout, then 4 epochs of minibatch SGD regress on them;
# LayerNorm in the Q-network, no replay buffer, no target network. The reward arrives only
# at an episode's end (§4.2), and λ carries it back through the episode in one update.
# Run: `rfusion train --config configs/train/rfusion.yaml world.backend=mujoco_c` (GPU: banks
# settle in MuJoCo C on the host's threads); the run stops at train.max_wall_s with the policy
# it has reached exported. `scripts/learn_compare.py` measures it against the DQN of gpu.yaml.
base: ../default.yaml
env:
  valid_features: true    # layout +2: P(valid range) from each grid move
  dop_features: true      # layout +4: predicted sigma after one more valid range from each move
train:
  algo: pqn               # the learner: PQN (agents/pqn.py)
  layer_norm: true        # LayerNorm before each hidden ReLU: what keeps TD stable without a target net
  n_envs: 4096            # parallel envs: the rollout's width (must divide over train.n_devices)
  rollout_steps: 16       # vectorized steps per rollout: longer than most episodes (5-14 steps)
  lam: 0.9                # λ of the Q(λ) targets (scripts/learn_compare.py: 0.65 and 0.9 learn alike)
  epochs: 4               # passes over each rollout: 4 updates of 4096 per vectorized step, as gpu.yaml's DQN
  batch_size: 4096        # minibatch: 16 per epoch of a 65536-transition rollout
  total_steps: 67108864   # env steps in total (64 M): 1024 rollouts of 4096 envs x 16 steps
  chunk_steps: 1048576    # 16 rollouts per jitted chunk (log line, checkpoint)
  lr: 0.0003              # Adam step size at the start
  lr_decay: 1.0           # ... falling linearly to zero over training
  gamma: 0.9              # §6.3: discount 0.9
  eps_start: 1.0          # ε-greedy start
  eps_end: 0.05           # ε-greedy end
  eps_decay_frac: 0.25    # ε decays over the first quarter of training
  hidden: [256, 256]      # Q-network MLP widths (as gpu.yaml's DQN)
  max_grad_norm: 10.0     # gradient clipping by global norm
  n_seeds: 1              # agents trained at once (vmapped); train.n_seeds=3 for three seeds
  seed: 0                 # base seed: agent i uses fold_in(PRNGKey(seed), i)
  n_devices: 0            # 0: shard the envs over all local devices
  checkpoint_every: 8     # chunks between checkpoints
  eval_episodes: 1024     # greedy episodes on held-out scenes at the end
  eval_scenes: 64         # held-out scenes built when eval_bank is empty
  reset_frac: 0.25        # at most 25% of envs start a new scene per step (BatchedAutoReset)
  max_wall_s: 380         # stop after the chunk past 380 s: with banks and the final eval, 9 min
  teacher_frac: 0.5       # half the exploratory moves from the pvalid planner
  teacher_margin_w: 1.0   # DQfD margin loss toward the planner's move, kept all run (a fade lost travel)
  teacher_margin: 0.5     # the margin
  teacher_lam: 0.05       # the teacher: two-move pvalid planner, λ 0.05, togo 2
  teacher_togo: 2.0
  teacher_pvalid: true
  out_dir: runs/rfusion   # run folder
