"""The retrieval env (§4.2): pure ``reset(key)`` / ``step(state, action)``; the caller jits and
vmaps. One vantage point per step: move, orientation module, RF + depth, fusion, features,
localization, stop rule (see :mod:`rfusion_jax.env.core`, shared with the CPU reference).

::

    env = make_env(cfg, bank)            # obs_size, num_actions, feature_layout
    state = env.reset(key)               # draws a scene, a target, an initial pose; measures
    state = env.step(state, action)      # action: int32 index into the 5x5x3 grid
    state = env.step_to(state, pos_m)    # absolute target pose (baselines, e.g. the array)

``State`` follows MuJoCo Playground: ``data`` (the episode, with the PRNG key, split every
step), ``obs`` (F,) float32 in ``fusion.FEATURE_LAYOUT`` order, ``reward`` () float32 (§4.2:
ζ − β·d_total − η·N when grasped, given on the last step, else 0), ``done`` () bool,
``metrics`` (per-episode values, valid when done, see ``core.METRIC_NAMES``) and ``info``
(``terminal_obs``; ``step`` carries the other entries of ``info`` over, so wrappers may keep
their bookkeeping there). Wrap with ``wrappers.AutoReset`` to start a fresh scene on done.

Each reset also draws the episode's world from ``cfg.truth`` (``sensors.truth``, a key folded
off the episode key; none at the calibrated world), kept in ``data.world``: the sensors measure
it, everything after them reads the calibration (docs/calibration.md).

The env satisfies Brax's ``Env`` interface (``observation_size``, ``action_size``,
``reset(rng)``, ``step(state, action)``), so Brax's ``VmapWrapper`` and ``EpisodeWrapper`` run
it unchanged; see :class:`RetrievalEnv` for what is left out and why.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from rfusion_jax import fusion
from rfusion_jax.actions import (
    action_offsets,
    apply_action,
    clip_to_reach,
    min_tool_height,
    num_actions,
    tool_box,
)
from rfusion_jax.config import Config, ConfigError
from rfusion_jax.env.core import (
    EnvData,
    Scene,
    bank_tables,
    empty_data,
    pick_scene,
    visit,
    world_scene,
)
from rfusion_jax.sensors.camera import geoms_from_cell, make_camera
from rfusion_jax.sensors.rf import draw_noise
from rfusion_jax.sensors.truth import (
    WORLD_STREAM,
    WorldDraw,
    draw_world,
    world_config,
    world_varies,
)
from rfusion_jax.world.bank import PileBank
from rfusion_jax.world.scene import Cell, build_cell, geom_poses


@flax.struct.dataclass
class State:
    data: EnvData
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


def visit_draws(cfg: Config, key: jax.Array) -> tuple:
    """The random inputs of one vantage point from the episode key: (next key, RF draws
    (K + 1,) for the orientation module's yaws, k-means uniforms (k,), camera-noise key).
    The CPU reference's parity test replays these. The RF draws are the world's RF level's
    (``sensors.truth.world_config``)."""
    key, k_rf, k_km, k_cam = jax.random.split(key, 4)
    rf_draws = draw_noise(k_rf, (int(cfg.env.max_rotations) + 1,), world_config(cfg))
    km = jax.random.uniform(k_km, (int(cfg.fusion.n_clusters),))
    return key, rf_draws, km, k_cam


class RetrievalEnv:
    """The jitted retrieval env over a pile bank (see the module docstring).

    **Brax.** ``observation_size`` (F) and ``action_size`` (the number of grid actions: an
    action is one int32 index in ``[0, action_size)``, not a vector of that size), ``reset`` and
    ``step`` are Brax's ``Env`` interface, and ``State`` carries the fields its wrappers use
    (``obs``, ``reward``, ``done``, ``metrics``, and ``info``, which ``step`` passes on: Brax's
    ``EpisodeWrapper`` counts ``steps`` and ``truncation`` there). The class satisfies the
    interface without subclassing ``brax.envs.Env``: that base would make brax (and, through
    ``brax.envs``, its four physics pipelines) a dependency of the env for an ``isinstance``
    that only Brax's SAC and ARS trainers (continuous actions, not this env) check, and its
    abstract ``backend`` names the physics pipeline a step runs, which here is none (the piles
    were settled when the bank was built). For the same reason the state keeps Playground's
    ``data`` where Brax's has ``pipeline_state``. Brax's ``AutoResetWrapper`` needs
    ``pipeline_state`` and, on done, replays the first state cached at reset, so every episode
    of an env would start in the same scene; use ``wrappers.AutoReset`` (or
    ``BatchedAutoReset``), which draws a fresh scene with a fresh key.
    """

    def __init__(self, cfg: Config, bank: PileBank, cell: Cell | None = None):
        if cfg.env.max_vantage_points < 2:
            raise ConfigError("env.max_vantage_points must be ≥ 2 (the reset takes the first)")
        self.cfg = cfg
        self.cell = build_cell(cfg) if cell is None else cell
        self.tables_np = bank_tables(cfg, bank, self.cell)
        self.tables = {k: jnp.asarray(v) for k, v in self.tables_np.items()}
        self.n_scenes = int(bank.n_scenes)
        self.geoms = geoms_from_cell(self.cell)
        self.camera = make_camera(
            cfg.camera, cfg.tool, self.geoms, noise_scale_max=float(cfg.truth.depth_noise_scale[1])
        )
        self.offsets = jnp.asarray(action_offsets(cfg.env))
        self.num_actions = num_actions(cfg.env)
        self.obs_size = fusion.feature_size(cfg)
        self.feature_layout = fusion.layout_meta(cfg)
        self.feature_layout_slices = fusion.feature_slices(cfg)
        self.max_vantage_points = int(cfg.env.max_vantage_points)
        # the reset takes vantage point 1, so an episode lasts at most T - 1 steps
        self.max_episode_steps = self.max_vantage_points - 1
        self._geom_slot = np.asarray(self.cell.geom_slot)

    # ---------------------------------------------------------------- sensing
    def geom_active(self, active: jax.Array) -> jax.Array:
        """(ngeom,) bool: geoms of active slots, plus every static geom."""
        slot = self._geom_slot
        return jnp.where(jnp.asarray(slot >= 0), active[np.maximum(slot, 0)], True)

    def render(
        self,
        key: jax.Array,
        scene: Scene,
        tool_pos_m: jax.Array,
        yaw_rad: jax.Array,
        world: WorldDraw | None = None,
    ) -> jax.Array:
        """Depth image (H, W) m of ``scene`` from the wrist camera (noise per camera config),
        from the camera's true pose in ``world`` (None: the calibrated camera)."""
        xpos, xmat = geom_poses(self.cell, scene.obj_pos, scene.obj_quat, scene.geom_size)
        active = self.geom_active(scene.active)
        depth, _ = self.camera(key, xpos, xmat, scene.geom_size, active, tool_pos_m, yaw_rad, world)
        return depth

    def draw_world(self, key: jax.Array) -> WorldDraw | None:
        """The episode's world (``sensors.truth``) from the episode key, by a key folded off
        it (the scene, pose and per-step streams are untouched); None at the calibrated world,
        where nothing is drawn."""
        if not world_varies(self.cfg.truth):
            return None
        return draw_world(self.cfg, jax.random.fold_in(key, WORLD_STREAM))

    def _visit(
        self, data: EnvData, pos_m: jax.Array, allow_stop: Any = True, force_stop: Any = False
    ) -> State:
        cfg = self.cfg
        key, rf_draws, km, k_cam = visit_draws(cfg, data.key)
        data, obs, reward, done, metrics = visit(
            cfg,
            data.replace(key=key),
            pos_m,
            rf_draws,
            km,
            k_cam,
            self.render,
            jnp,
            allow_stop,
            force_stop,
        )
        return State(
            data=data,
            obs=obs,
            reward=reward,
            done=done,
            metrics=metrics,
            info={"terminal_obs": obs},
        )

    # ---------------------------------------------------------------- API
    @property
    def observation_size(self) -> int:
        """F, the length of ``obs`` (Brax's ``Env`` interface; ``obs_size`` here)."""
        return self.obs_size

    @property
    def action_size(self) -> int:
        """The number of grid actions (Brax's ``Env`` interface; ``num_actions`` here)."""
        return self.num_actions

    @property
    def unwrapped(self) -> RetrievalEnv:
        """The env itself (Brax's ``Env`` interface; wrappers forward to it)."""
        return self

    def draw_scene(self, key: jax.Array) -> Scene:
        """A random bank scene and target: the bank's target if set, else a random active
        object over the workspace (see :func:`targetable`)."""
        k_idx, k_tgt = jax.random.split(key)
        idx = jax.random.randint(k_idx, (), 0, self.n_scenes)
        act = self.tables["targetable"][idx]
        rand_t = jax.random.categorical(k_tgt, jnp.where(act, 0.0, -jnp.inf))
        fixed = self.tables["target"][idx]
        target = jnp.where(fixed >= 0, fixed, rand_t).astype(jnp.int32)
        return pick_scene(self.tables, idx, target, jnp)

    def initial_pose(self, key: jax.Array, pile_top_m: jax.Array) -> tuple:
        """Uniform tool position in the reachable box above the pile (with ``env.reach=ur5e``
        pulled into the arm's reach); (pos (3,), z_min ())."""
        lo, hi = tool_box(self.cfg)
        z_min = min_tool_height(self.cfg, pile_top_m, jnp)
        u = jax.random.uniform(key, (3,))
        xy = jnp.asarray(lo[:2]) + u[:2] * jnp.asarray(hi[:2] - lo[:2])
        z = z_min + u[2] * (hi[2] - z_min)
        pos = jnp.concatenate([xy, z[None]])  # inside the box: only env.reach=ur5e moves it
        return clip_to_reach(self.cfg, pos, z_min, jnp), z_min

    def reset_to(
        self, key: jax.Array, scene: Scene, init_pos_m: jax.Array, world_key: Any = None
    ) -> State:
        """Start an episode in a given scene at a given tool position (clipped), yaw 0, in a
        world drawn from ``world_key`` (``cfg.truth``; default ``key``): an evaluation passes
        its trial's key, so a re-localization meets the world its trial started in."""
        z_min = min_tool_height(self.cfg, scene.pile_top_m, jnp)
        pos = clip_to_reach(self.cfg, init_pos_m, z_min, jnp)
        world = self.draw_world(key if world_key is None else world_key)
        data = empty_data(self.cfg, jnp, key, world_scene(scene, world), pos, z_min, world)
        return self._visit(data, pos)

    def _reset_input(self, key: jax.Array) -> tuple:
        world = self.draw_world(key)
        key, k_scene, k_pos = jax.random.split(key, 3)
        scene = self.draw_scene(k_scene)
        pos, z_min = self.initial_pose(k_pos, scene.pile_top_m)
        scene = world_scene(scene, world)
        return empty_data(self.cfg, jnp, key, scene, pos, z_min, world), pos

    def _step_input(self, state: State, action: jax.Array) -> tuple:
        d = state.data
        target = apply_action(
            self.cfg, d.tool_pos_m, jnp.asarray(action, jnp.int32), d.z_min_m, self.offsets, jnp
        )
        return d, target

    def reset(self, key: jax.Array) -> State:
        """A fresh episode: scene, target, initial pose, and the first measurement."""
        return self._visit(*self._reset_input(key))

    def step(self, state: State, action: jax.Array) -> State:
        """Move by grid action ``action`` (int32 ()) and take the next vantage point."""
        return _carry_info(state, self._visit(*self._step_input(state, action)))

    def step_and_reset(self, state: State, action: jax.Array, reset_key: jax.Array) -> tuple:
        """``(step(state, action), reset(reset_key))`` as ONE vantage-point computation
        vmapped over the pair: the same results, but the visit is traced and compiled once
        (``wrappers.AutoReset`` uses it; compile time dominates on CPU)."""
        pair = jax.tree_util.tree_map(
            lambda a, b: jnp.stack([a, b]),
            self._step_input(state, action),
            self._reset_input(reset_key),
        )
        out = jax.vmap(self._visit)(*pair)
        first = jax.tree_util.tree_map(lambda x: x[0], out)
        second = jax.tree_util.tree_map(lambda x: x[1], out)
        return _carry_info(state, first), second

    def step_to(
        self, state: State, target_pos_m: jax.Array, allow_stop: Any = True, force_stop: Any = False
    ) -> State:
        """Move to an absolute tool position (clipped to reach) and take a vantage point.

        ``allow_stop=False`` turns the stop rule off (fixed-length baselines);
        ``force_stop=True`` ends the episode after this point.
        """
        d = state.data
        target = clip_to_reach(self.cfg, target_pos_m, d.z_min_m, jnp)
        return _carry_info(state, self._visit(d, target, allow_stop, force_stop))


def _carry_info(state: State, nxt: State) -> State:
    """``nxt`` with the entries of ``state.info`` it does not set itself (a wrapper's step
    counters, for one): a step keeps the ``info`` structure the way Brax's envs do."""
    return nxt.replace(info={**state.info, **nxt.info})


def make_env(cfg: Config, bank: PileBank, cell: Cell | None = None) -> RetrievalEnv:
    """The retrieval env for a config and a pile bank (``world.bank.PileBank``)."""
    return RetrievalEnv(cfg, bank, cell)


__all__ = ["State", "RetrievalEnv", "make_env", "bank_tables", "pick_scene", "visit_draws"]
