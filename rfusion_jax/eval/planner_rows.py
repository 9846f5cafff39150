"""The geometry planner as a policy of the evaluation: rows beside RFusion and the array.

``eval.planner_lams`` runs the two-move ``pvalid`` planner of :mod:`rfusion_jax.planner` (no
oracle, no gate, the last leg to the grasp point weighted ``eval.planner_togo``, a view without
a range costing ``planner.MISS_M``) on the main trials, one row per λ. It steps the eval's
own localization rollout (``policies.make_localize``) with :func:`planner_act` as the policy
step and :func:`planner_params` as its parameters: the same step and parameters as
``scripts/dop_greedy.py``'s ``greedy_2moves_pv`` rows (``--togo 2``: its
``greedy_2moves_pv_lam_λ_togo_2`` rows), so a row here is that script's row on the same trials.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from rfusion_jax.config import Config
from rfusion_jax.planner import MISS_M, compiler_options, planner_action


def planner_act(
    cfg: Config, env: Any, params: dict, state: Any, carry: Any, key: Any, pvalid: bool = True
) -> tuple:
    """The planner's move, with ``policies.act``'s signature and return: (target (3,),
    allow_stop (), force_stop (), carry). ``params`` from :func:`planner_params` (traced, so
    one compiled program serves every λ); ``key`` is unused (the planner is deterministic);
    ``pvalid`` (static): expected costs under the planner's model of which views read the tag
    (the rows' planner; ``scripts/dop_greedy.py`` also runs it off)."""
    del key
    a, cand = planner_action(
        cfg,
        env.offsets,
        state.data,
        params["lam"],
        two_moves=params["two_moves"],
        oracle=params["oracle"],
        gate=params["gate"],
        togo=params["togo"],
        pvalid=pvalid,
        miss_m=params["miss"],
    )
    return cand[a], carry.allow_stop, jnp.asarray(False), carry


def planner_params(lam: float, togo: float = 2.0) -> dict:
    """The two-move ``pvalid`` planner at ``lam`` (m of σ per m moved) with the last leg
    weighted ``togo``: the parameters :func:`planner_act` reads."""
    return {
        "lam": jnp.float32(lam),
        "oracle": jnp.asarray(False),
        "two_moves": jnp.asarray(True),
        "gate": jnp.asarray(False),
        "togo": jnp.float32(togo),
        "miss": jnp.float32(MISS_M),
    }


def row_name(lam: float) -> str:
    """The run's variant name of the planner at ``lam``: ``lam_0.05``."""
    return f"lam_{float(lam):g}"


__all__ = ["planner_act", "planner_params", "compiler_options", "row_name"]
