# CPU smoke of the whole suite (minutes on 2 cores): a 10-slot cell, 10 evaluation scenes,
# 4 trials per cell. `rfusion eval --config configs/eval/small.yaml eval.policy=RUN`, where RUN
# was trained on the same world (e.g. configs/train/default.yaml with these world keys).
base: paper.yaml
world:
  n_slots: 10
  n_objects: 10
  settle_steps: 400
  batch_size: 16
  backend: mujoco_c
  eval_distractors: [4, 8]
  nlos_views: [3, 4]
eval:
  n_trials: 4
  n_scenes: 10
  batch_size: 8
  max_picks: 6
  out_dir: reports/small
  policy_rf_only: ""      # the smoke skips the RL-no-vision ablation (paper.yaml names the shipped one)
