"""The learning sections: the env (actions, reward, features), training and evaluation."""

from __future__ import annotations

from dataclasses import dataclass

from rfusion_jax.config.fields import ConfigError, check_len, setting


@dataclass(frozen=True)
class EnvConfig:
    """The retrieval RL problem (§4.2)."""

    action_extent_m: tuple = setting((0.40, 0.60, 0.05), "action grid extent x, y, z (m) (§4.2)")
    action_counts: tuple = setting((5, 5, 3), "grid points per axis (5x5x3 = 75 actions)")
    max_vantage_points: int = setting(
        13, "episode ends after this many vantage points (Fig. 8)", 1, 100
    )
    zeta: float = setting(5.0, "reward ζ for a grasp (§4.2)", -1e3, 1e3)
    beta: float = setting(1.0, "reward β per metre traveled", -1e3, 1e3)
    eta: float = setting(0.1, "reward η per vantage point", -1e3, 1e3)
    # "Grasped" (reward §4.2, footnote 8) is decided from the estimate alone: the grasp network
    # picks inside a 5 cm circular attention mask around it (§5, §6.3), so an estimate within
    # the mask radius of the tag puts the tag under the mask. Distance is to the closest point
    # of the tag rectangle, as the paper measures error (§7).
    grasp_tol_m: float = setting(
        0.05,
        "grasped if the estimate is within this of the tag (m): "
        "the 5 cm attention-mask radius (§6.3)",
        0.001,
        1.0,
    )
    pile_clearance_m: float = setting(
        0.20,
        "the tool stays this far above the top of the pile (m); "
        "≥ camera.min_range_m so the pile stays in depth range",
        0.0,
        1.0,
    )
    pregrasp_height_m: float = setting(0.15, "grasp point: estimate raised by this (m)", 0.0, 1.0)
    rotation_step_deg: float = setting(30.0, "orientation module rotation step (deg)", 1.0, 180.0)
    max_rotations: int = setting(6, "rotations per vantage point before moving on", 0, 36)
    reach: str = setting(
        "box",
        "where the tool may go: box (x, y over the workspace, tool.height_range_m above the "
        "table) or ur5e (also within a downward-looking "
        "UR5e's reach, world/reach.py: a position out of reach is pulled toward the workspace "
        "center at its height; the box exceeds the arm's reach at its far, high corners)",
        choices=("box", "ur5e"),
    )
    rf_only: bool = setting(
        False,
        "localize from RF alone (trilateration over the workspace, no vision candidates): "
        "the RL-no-vision ablation (§9.2b); train it with train.feature_mask=rf_only",
    )
    stop_features: bool = setting(
        False,
        "show the policy how far the stop rule is from firing (feature layout 2: the latest "
        "estimate's predicted σ against fusion.stop_max_sigma_m, its move since the previous "
        "one against fusion.stop_move_m, valid ranges against fusion.stop_min_valid); "
        "off: feature layout 1",
    )
    valid_features: bool = setting(
        False,
        "show the policy which views will read the tag (feature valid_map, appended after the "
        "others: fusion.validity's chance of a valid range from each horizontal move of the "
        "action grid, the tag's dipole axis inferred from which past views were valid)",
    )
    dop_features: bool = setting(
        False,
        "show the policy what a range from each view would do to the fit (feature dop_map, "
        "appended last: the estimate's predicted σ after a range from each horizontal move "
        "of the action grid, and now, from the full JᵀJ of the valid ranges: the quantity "
        "the planner teacher ranks moves by)",
    )
    noise_features: bool = setting(
        False,
        "show the policy the ranging noise it meets (feature noise, appended last: "
        "log2(online σ / rf.noise_sigma_m) clipped to ±2, and the residual degrees of freedom "
        "behind it / the history capacity; fusion/noise.py)",
    )

    def validate(self) -> None:
        check_len("env.action_extent_m", self.action_extent_m, 3)
        check_len("env.action_counts", self.action_counts, 3)
        if any(int(c) < 1 for c in self.action_counts):
            raise ConfigError("env.action_counts entries must be ≥ 1")


@dataclass(frozen=True)
class TrainConfig:
    """Pure-JAX DQN (§4.2, §6.3) or PQN (``algo: pqn``)."""

    algo: str = setting(
        "dqn",
        "the learner: dqn (double DQN, replay buffer, target network: agents/dqn.py) or pqn "
        "(Q(λ) over on-policy rollouts, LayerNorm, no replay or target network: agents/pqn.py)",
        choices=("dqn", "pqn"),
    )
    n_envs: int = setting(64, "parallel envs", 1, 1 << 22)
    total_steps: int = setting(20000, "env steps in total (all envs)", 1, 1 << 40)
    chunk_steps: int = setting(
        1000, "env steps per jitted chunk (logging, checkpoints)", 1, 1 << 30
    )
    buffer_size: int = setting(20000, "replay capacity (transitions)", 1, 1 << 30)
    min_buffer: int = setting(1000, "transitions before learning starts", 1, 1 << 30)
    batch_size: int = setting(128, "minibatch (§6.3)", 1, 1 << 20)
    lr: float = setting(1e-3, "Adam learning rate", 1e-7, 1.0)
    gamma: float = setting(0.9, "discount (§6.3)", 0.0, 1.0)
    travel_cost: float = setting(
        -1.0,
        "the learner's reward cost per metre (β of §4.2's ζ − β·d − η·N) in training only; "
        "the env, its logged return and every evaluation keep env.beta; <0: env.beta",
        -1.0,
        100.0,
    )
    eps_start: float = setting(1.0, "ε-greedy start", 0.0, 1.0)
    eps_end: float = setting(0.05, "ε-greedy end", 0.0, 1.0)
    eps_decay_frac: float = setting(0.5, "fraction of training over which ε decays", 0.0, 1.0)
    target_period: int = setting(250, "updates between target-network syncs", 1, 1 << 30)
    updates_per_step: int = setting(1, "gradient updates per vectorized env step", 1, 1000)
    hidden: tuple = setting((256, 256), "Q-network hidden sizes")
    double_dqn: bool = setting(True, "double-DQN targets")
    n_seeds: int = setting(1, "seeds trained at once (vmapped)", 1, 4096)
    seed: int = setting(0, "base seed", 0, 2**31 - 1)
    feature_mask: str = setting(
        "all", "features the policy sees: all or rf_only", choices=("all", "rf_only")
    )
    out_dir: str = setting("runs/default", "run folder (config, metrics, checkpoints, plots)")
    n_devices: int = setting(0, "devices the envs are sharded over (0: all local devices)", 0, 4096)
    max_grad_norm: float = setting(10.0, "gradient clipping by global norm", 1e-6, 1e6)
    checkpoint_every: int = setting(1, "chunks between checkpoints", 1, 1 << 30)
    eval_episodes: int = setting(
        256, "greedy episodes on held-out scenes at the end of a run", 0, 1 << 24
    )
    bank: str = setting(
        "",
        "pile bank of training scenes (.npz from `rfusion scenes`); empty: build "
        "world.n_scenes scenes (seed world.seed) into the run folder",
    )
    eval_bank: str = setting(
        "",
        "pile bank of held-out evaluation scenes (§7); empty: build "
        "train.eval_scenes scenes (seed eval.seed) into the run folder",
    )
    eval_scenes: int = setting(
        32, "evaluation scenes built when train.eval_bank is empty", 1, 1 << 20
    )
    teacher_frac: float = setting(
        0.0,
        "share of the ε-exploratory actions taken from the two-move geometry planner "
        "(rfusion_jax/planner) instead of uniformly at random; 0: plain ε-greedy",
        0.0,
        1.0,
    )
    teacher_lam: float = setting(
        0.05, "the teacher planner's λ: m of predicted σ per m of travel", 0.0, 10.0
    )
    teacher_togo: float = setting(
        0.0,
        "the teacher planner also charges λ · this · the distance left from its plan's end to "
        "the grasp point (d_total's last leg); 0: moves only",
        0.0,
        10.0,
    )
    teacher_pvalid: bool = setting(
        False,
        "the teacher planner ranks moves by their expected cost under its model of which "
        "views read the tag (planner.valid_prob) instead of assuming every range valid",
    )
    teacher_margin_w: float = setting(
        0.0,
        "weight of a large-margin loss (DQfD's J_E) that pulls the greedy action toward the "
        "planner's on every replayed state; the planner labels the states the agent itself "
        "visits, as DAgger does; 0: off",
        0.0,
        1e3,
    )
    teacher_margin: float = setting(
        0.8, "that loss's margin: how far (reward units) other actions must stay below", 0.0, 100.0
    )
    teacher_margin_decay: float = setting(
        0.0,
        "PQN: the margin loss's weight falls linearly to 0 over this fraction of training, so "
        "the planner only bootstraps and RL alone shapes the final policy; 0: constant weight",
        0.0,
        1.0,
    )
    init_policy: str = setting(
        "",
        "policy .npz (from `rfusion train`) whose Q-network starts the online and target "
        "networks (fine-tuning, e.g. under other stop gates); empty: random initialization",
    )
    max_wall_s: float = setting(
        0.0,
        "stop after the chunk that passes this wall time (s), with a checkpoint and the "
        "policy so far exported (--resume continues); 0: no limit",
        0.0,
        1e9,
    )
    tensorboard: bool = setting(
        True,
        "also write each metrics.jsonl line as TensorBoard scalars to <out_dir>/tb/ (a small "
        "events file written without any dependency: training/tensorboard.py)",
    )
    layer_norm: bool = setting(
        False, "PQN: LayerNorm before each hidden ReLU of the Q-network (the DQN's has none)"
    )
    rollout_steps: int = setting(
        16, "PQN: vectorized env steps per rollout (its Q(λ) targets look this far)", 1, 1 << 16
    )
    lam: float = setting(
        0.65, "PQN: λ of the Q(λ) targets (0: one-step Q-learning, 1: Monte Carlo)", 0.0, 1.0
    )
    epochs: int = setting(
        2,
        "PQN: passes over each rollout, in minibatches of train.batch_size (n_envs · "
        "rollout_steps must be a multiple of it)",
        1,
        1000,
    )
    lr_decay: float = setting(
        0.0,
        "PQN: the learning rate falls linearly by this fraction of itself over training "
        "(1: to zero at the end); 0: constant",
        0.0,
        1.0,
    )
    reset_frac: float = setting(
        1.0,
        "auto-reset budget: fraction of envs that can start a new "
        "episode per step without resetting all (BatchedAutoReset); 1: every "
        "env resets under a mask (AutoReset)",
        0.0,
        1.0,
    )

    def validate(self) -> None:
        if self.eps_end > self.eps_start:
            raise ConfigError(
                f"train.eps_end={self.eps_end} must be ≤ train.eps_start={self.eps_start}"
            )
        if self.min_buffer > self.buffer_size:
            raise ConfigError(
                f"train.min_buffer={self.min_buffer} exceeds train.buffer_size="
                f"{self.buffer_size}: learning would never start"
            )
        if self.buffer_size < self.n_envs:
            raise ConfigError(
                f"train.buffer_size={self.buffer_size} must be ≥ train.n_envs="
                f"{self.n_envs} (one replay row holds one step of every env)"
            )
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise ConfigError(f"train.hidden={self.hidden} must list positive layer widths")
        if self.reset_frac <= 0.0:
            raise ConfigError(f"train.reset_frac={self.reset_frac} must be > 0 (1: AutoReset)")


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation of policies and the paper's experiments (§8, §9)."""

    n_trials: int = setting(1000, "trials per cell", 1, 1 << 24)
    seed: int = setting(1, "evaluation seed (scenes not seen in training)", 0, 2**31 - 1)
    policy: str = setting("", "policy file (.npz) or run folder; empty: the shipped checkpoint")
    out_dir: str = setting("reports/latest", "report folder")
    # Array baseline (§9.2a): the paper's 55 × 40 cm aperture, its long side along the
    # workspace's long axis (world y: workspace_m = 0.7 × 1.0), so x spans 40, y spans 55.
    array_span_xy_m: tuple = setting((0.40, 0.55), "array baseline: 3x3 grid span in x, y (m)")
    array_height_m: float = setting(
        0.50, "array baseline: tool height above the table (m)", 0.0, 2.0
    )
    experiments: tuple = setting(
        ("fig8", "fig9", "fig10", "fig11", "fig12", "fig13", "fig14", "table1", "table2"),
        "experiments to run",
    )
    policy_rf_only: str = setting(
        "",
        "RL-no-vision policy (trained with train.feature_mask=rf_only): "
        ".npz or run folder; empty: that ablation is reported as missing",
    )
    bank: str = setting(
        "",
        "evaluation pile bank (.npz, §7 scenes); empty: build eval.n_scenes "
        "scenes (seed eval.seed) into the report folder",
    )
    n_scenes: int = setting(
        200,
        "evaluation scenes built when eval.bank is empty (cycled over the "
        "five scenario types; trials reuse them with new poses and noise)",
        5,
        1 << 24,
    )
    batch_size: int = setting(256, "trials per jitted batch", 1, 1 << 22)
    square_m: float = setting(0.6, "no-RL-vision: the paper's '0.6 m square' (§9.2b)", 0.01, 2.0)
    square_reading: str = setting(
        "diagonal",
        "square_m is the square's diagonal (it reproduces "
        "the paper's travel) or its side; the report shows both",
        choices=("diagonal", "side"),
    )
    stop_moves_cm: tuple = setting((1.0, 4.0, 6.0), "Fig. 9: stop-rule X values (cm)")
    stop_counts: tuple = setting((2, 3), "Fig. 9: stop-rule k values (consecutive estimates)")
    planner_lams: tuple = setting(
        (),
        "the two-move pvalid geometry planner (rfusion_jax.planner) at these λ (m of σ per m "
        "moved) as rows beside RFusion and the array on the main trials; empty: not run",
    )
    planner_togo: float = setting(
        2.0,
        "the planner rows' weight on the last leg from a plan's end to the grasp point "
        "(rfusion_jax.planner's togo; 2: the planner the learning targets compare against)",
        0.0,
        100.0,
    )
    fig10_errors_cm: tuple = setting(
        (1.0, 2.0, 4.0, 8.0),
        "Fig. 10: injected localization errors (cm), in a random horizontal direction",
    )
    table1_angles_deg: tuple = setting(
        (0.0, 30.0, 60.0, 90.0, 120.0, 150.0), "Table 1: tag dipole angles from world x (deg)"
    )
    mask_radius_m: float = setting(
        0.05,
        "grasp attention mask radius around the estimate (m) "
        "(§6.3 '5 cm circular mask', read as a radius)",
        0.001,
        1.0,
    )
    finger_half_open_m: float = setting(
        0.04,
        "grasp quality: finger offset from the grasp center (m); Robotiq 2F-85 opens 8.5 cm",
        0.005,
        0.2,
    )
    grasp_clearance_m: float = setting(
        0.02,
        "grasp quality: height the center stands above both "
        "fingers' surface for full clearance (m)",
        0.001,
        0.5,
    )
    grasp_flat_m: float = setting(
        0.02, "grasp quality: 3x3 height range that scores 1/e (m)", 0.001, 0.5
    )
    grasp_noise_floor_m: float = setting(
        0.001,
        "grasp quality: clearance counts above this (m); under it is depth noise, which "
        "would let bare table outscore the flat top of an item wider than the fingers",
        0.0,
        0.05,
    )
    # grasp_fail_min/max are calibrated so that retrieval from a paper-like estimate aborts
    # about as often as the paper's trials (2 of 50, §9.5); docs/design.md says how.
    grasp_fail_min: float = setting(0.05, "chance a grasp of quality 1 holds nothing", 0.0, 1.0)
    grasp_fail_max: float = setting(0.3, "chance a grasp of quality 0 holds nothing", 0.0, 1.0)
    grasp_fail_power: float = setting(
        1.0, "fail chance = min + (max - min) (1 - quality)^power", 0.01, 100.0
    )
    abort_after: int = setting(
        3, "abort after this many consecutive grasps that hold nothing (§9.5)", 1, 100
    )
    max_picks: int = setting(15, "grasp attempts per trial before it counts as failed", 1, 1000)
    relocalize_check: str = setting(
        "range",
        "when a trial re-localizes (§5 'Recovering from errors'): 'range' = a new RF range at "
        "the grasp view before each re-attempt disagrees with the estimate by > check_tol_m; "
        "'oracle' = the true tag moved > moved_tol_m after a wrong pick",
        choices=("range", "oracle"),
    )
    check_tol_m: float = setting(
        0.06,
        "range check: re-localize when the view's round trip differs from the estimate's by "
        "more than this (m); the ring tolerance, ≈ 4σ of the noise core",
        0.0,
        1.0,
    )
    max_relocalizations: int = setting(
        3, "re-localizations per trial at most (range check and bare-mask check together)", 0, 100
    )
    relocalize_bare: bool = setting(
        True,
        "re-localize instead of grasping when the depth image shows bare table in the whole "
        "attention mask (grasping.bare_mask): the tag is on an item, so the estimate is wrong; "
        "a single range from above the estimate cannot see a horizontal error",
    )
    bare_table_m: float = setting(
        0.006,
        "bare-mask check: the mask's highest surface at most this far above the table (m); "
        "below the thinnest item (the notebook, 16 mm) and above depth noise",
        0.0,
        0.1,
    )
    moved_tol_m: float = setting(
        0.02,
        "oracle check: a target whose tag moved more than this after a pick is re-localized (m)",
        0.0,
        1.0,
    )
    resume: bool = setting(
        True,
        "reuse finished runs cached in eval.out_dir (run-*.npz) whose "
        "config and policy files match, so the suite can span several calls",
    )
    replot: bool = setting(
        False,
        "rebuild the report (tables, PNGs, REPORT.md) from eval.out_dir's "
        "results.npz and meta.json without running anything",
    )
    target_min_tilt_deg: float = setting(
        0.0,
        "§7 trials only on scenes whose target tag's dipole tilts at least this far from the "
        "table plane (deg); 0: every scene",
        0.0,
        90.0,
    )
    scene_piles: int = setting(
        -1,
        "piles per §7 evaluation scene (the target's first); -1: each scenario type's own "
        "(0, 1, 1, 2, 2)",
        -1,
        8,
    )
    stress_cells: tuple = setting(
        (),
        "the stress suite's cells (eval.experiments=[stress], docs/stress.md): each "
        "'NAME KEY=VALUE ...', one world-only perturbation of this config",
    )

    def validate(self) -> None:
        known = ("fig8", "fig9", "fig10", "fig11", "fig12", "fig13", "fig14", "table1", "table2")
        bad = [e for e in self.experiments if e not in known + ("stress",)]
        if bad:
            raise ConfigError(
                f"eval.experiments has unknown {bad}; choose from {list(known) + ['stress']}"
            )
        if "stress" in self.experiments and (len(self.experiments) > 1 or not self.stress_cells):
            raise ConfigError(
                "eval.experiments=[stress] runs alone and needs eval.stress_cells "
                "(configs/eval/stress.yaml)"
            )
        if self.scene_piles == 0:
            raise ConfigError("eval.scene_piles must be -1 (the scenario's own) or 1-8")
        if self.grasp_fail_min > self.grasp_fail_max:
            raise ConfigError("eval.grasp_fail_min must be ≤ eval.grasp_fail_max")
        if any(not float(lam) >= 0.0 for lam in self.planner_lams):
            raise ConfigError(f"eval.planner_lams must be ≥ 0, got {list(self.planner_lams)}")

        if not self.stop_moves_cm or not self.stop_counts or not self.fig10_errors_cm:
            raise ConfigError(
                "eval.stop_moves_cm, eval.stop_counts and eval.fig10_errors_cm must not be empty"
            )
