"""The geometry planner: two-move D-optimal vantage points on the action grid.

A yardstick for the stop gates (``scripts/dop_greedy.py``) and the DQN's teacher
(``agents/teacher.py``).

The stop rule fires only once the estimate's predicted 3D std (``fusion.stop_max_sigma_m``) and
its valid-range count (``fusion.stop_min_valid``) allow it, so the travel a policy needs is set
by how fast its vantage points build a good range geometry. :func:`planner_action` picks, for
one env, the grid action that minimizes

    σ_pred(after the move) + λ · move length,

where σ_pred is ``rf.noise_sigma_m`` · sqrt(trace((JᵀJ + εI)⁻¹)) over the valid ranges so far
plus the candidate's own (assumed valid), J the round trip's gradient at the current estimate
(``oracle``: at the true tag, a bound no robot has), ε = 1e-3 so that the first moves, before
three ranges pin the fit, still rank by spread. After an invalid range (the orientation module
could not make it valid) it moves instead as close above the estimate as one move goes.
``two_moves`` ranks each move by the best pair of moves that starts with it (σ after both +
λ · both lengths); ``gate`` counts only the σ above the stop gate and lets the plan stop after
the first move, so once the gate is in reach it stays and measures again.
``togo`` adds λ · togo · the distance from the plan's last position to the grasp point
(``env.core.last_leg_m`` from the estimate), the last leg d_total ends with.

``pvalid`` replaces the rule after an invalid range by a model of which views will read the
tag (:func:`valid_prob`, ``fusion.validity``): the tag's dipole axis is unknown, so the
planner keeps ``validity.N_AXES`` axis hypotheses over the hemisphere, weighs each by how
well the link budget (``sensors.rf.snr_db`` at the estimate, no blockers, the best of the
orientation module's yaws) explains which past vantage points were valid, and predicts each
candidate's chance P of a valid range (the same function gives the policy its ``valid_map``
features under ``env.valid_features``). Each move is then ranked by its expected cost,
P · σ(with its range) + (1 − P) · (σ(without) + λ · ``MISS_M``), the second move chosen after
the first one's outcome. A tag standing up (axis near vertical) cannot be read from straight
above (its dipole has a null there) but can from the side, while the rule without ``pvalid``
moves back above the estimate.

``scripts/dop_greedy.py`` runs it beside the trained policy on the eval's trials;
``train.teacher_frac`` lets the DQN take some of its exploratory actions from it (the two-move
form at ``train.teacher_lam``). JAX only: it reads the env's ``State.data``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from rfusion_jax.actions import apply_action
from rfusion_jax.config import Config
from rfusion_jax.env.core import last_leg_m
from rfusion_jax.fusion import validity
from rfusion_jax.fusion.features import range_information, round_trip_jacobian, trace_inv3
from rfusion_jax.geometry import antenna_positions

EPS_H = 1e-3  # ridge on JᵀJ: ranks the first moves (fewer than 3 ranges) by spread
MISS_M = 0.3  # ``pvalid``: a vantage point without a valid range costs this much travel (m)
P_MIN = 0.1  # ``pvalid``: below this best chance anywhere, move to the likeliest view


def valid_prob(cfg: Config, data: Any, p: Any, cand: Any) -> Any:
    """P(valid range) (...) at candidate tool positions ``cand`` (..., 3) for a tag at ``p``
    (3,), from the past vantage points of the env's ``State.data`` (``fusion.validity``)."""
    taken = jnp.arange(data.hist_valid.shape[0]) < data.n_vantage
    return validity.valid_prob(
        cfg, p, data.hist_tool_m, data.hist_valid, taken, data.tool_yaw_rad, cand
    )


def planner_action(
    cfg: Config,
    offsets: Any,
    data: Any,
    lam: Any,
    two_moves: Any = True,
    oracle: Any = False,
    gate: Any = False,
    togo: Any = 0.0,
    pvalid: bool = False,
    miss_m: Any = MISS_M,
) -> tuple[Any, Any]:
    """One env's planned move (module doc): ``(action index () int32, candidate tool
    positions (A, 3))``. ``data`` is the env's ``State.data``; ``offsets`` the action grid
    (``env.offsets``); ``lam`` m of σ per m moved; the flags may be traced booleans.
    ``togo`` (≥ 0) also charges λ · togo · the distance left from the plan's last position to
    the grasp point over the estimate (the last leg of d_total), so moves that close in on it
    cost less than moves that leave it. ``pvalid`` (a Python bool: it adds work) ranks moves
    by their expected cost under :func:`valid_prob` instead of assuming every range valid, a
    vantage point without a range costing as much as ``miss_m`` of travel (the stop rule needs
    ``fusion.stop_min_valid`` valid ranges, and σ alone would let the plan wait where the tag
    cannot be read)."""
    d = data
    p = jnp.where(oracle, d.scene.tag_pos_m, d.estimate_m)
    n_act = offsets.shape[0]
    cand = apply_action(cfg, d.tool_pos_m, jnp.arange(n_act), d.z_min_m, offsets, jnp)
    tx_c, rx_c = antenna_positions(cand, d.tool_yaw_rad, cfg.tool, jnp)

    h = range_information(p, d.hist_tx_m, d.hist_rx_m, d.hist_valid, EPS_H)
    s0 = float(cfg.rf.noise_sigma_m)
    jc = round_trip_jacobian(p, tx_c, rx_c)  # (A, 3)
    h_c = h[None] + jc[:, :, None] * jc[:, None, :]
    move = jnp.linalg.norm(cand - d.tool_pos_m, axis=-1)
    # with "gate": σ under the stop gate is worth nothing more (hinge at fusion.stop_max_sigma_m)
    floor = jnp.where(gate, float(cfg.fusion.stop_max_sigma_m), 0.0)

    def cost(h_: Any, m_: Any) -> Any:  # σ above the floor + λ · travel
        return jnp.maximum(s0 * jnp.sqrt(trace_inv3(h_)) - floor, 0.0) + lam * m_

    # travel charged to each plan: its moves plus togo · the last leg left after it
    path = move + togo * last_leg_m(cfg, p, cand, jnp)  # (A,)
    score = cost(h_c, path)
    # two moves ahead: the best second move after each first one (A, A)
    cand2 = apply_action(cfg, cand[:, None], jnp.arange(n_act)[None], d.z_min_m, offsets, jnp)
    jc2 = round_trip_jacobian(p, *antenna_positions(cand2, d.tool_yaw_rad, cfg.tool, jnp))
    jj2 = jc2[..., :, None] * jc2[..., None, :]
    path2 = move[:, None] + jnp.linalg.norm(cand2 - cand[:, None], axis=-1)
    path2 = path2 + togo * last_leg_m(cfg, p, cand2, jnp)
    score2 = jnp.min(cost(h_c[:, None] + jj2, path2), axis=1)
    if pvalid:  # expected costs: the first range valid with P, the second assumed valid
        pv = valid_prob(cfg, d, p, cand)  # (A,)
        waste = lam * miss_m * (1.0 - pv)  # a vantage point spent without a range
        score = pv * score + (1.0 - pv) * cost(h[None], path) + waste
        miss2 = jnp.min(cost(h[None, None] + jj2, path2), axis=1)
        score2 = pv * score2 + (1.0 - pv) * miss2 + waste
    score2 = jnp.where(gate, jnp.minimum(score, score2), score2)  # may stop after one
    a_geom = jnp.argmin(jnp.where(two_moves, score2, score))
    if pvalid:  # no view likely to read the tag: go to the likeliest one
        return jnp.where(jnp.max(pv) >= P_MIN, a_geom, jnp.argmax(pv)).astype(jnp.int32), cand
    # the last range was invalid (even after the orientation module): every candidate looks
    # alike to the geometry, so close in on the tag's estimated column instead
    a_near = jnp.argmin(jnp.linalg.norm(cand[:, :2] - p[:2], axis=-1))
    last_ok = d.hist_valid[jnp.clip(d.n_vantage - 1, 0, d.hist_valid.shape[0] - 1)]
    return jnp.where(last_ok, a_geom, a_near).astype(jnp.int32), cand


def compiler_options() -> dict | None:
    """XLA options for a program that runs the planner (the eval's planner rows, a trainer with
    the planner as teacher): on a GPU, XLA's autotuner off for that program alone (with it, the
    ``pvalid`` planner did not finish compiling in 140 s on an H100, and took 6 s without:
    ``scripts/probes/teacher_cost.py``); elsewhere none."""
    return {"xla_gpu_autotune_level": 0} if jax.default_backend() == "gpu" else None
