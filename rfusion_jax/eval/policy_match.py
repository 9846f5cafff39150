"""Which policy file an evaluation runs, and what the evaluation must change to run it fairly.

A policy is named by a path (a ``policy.npz`` or its run folder, found from the working
directory or the checkout). The policy's file carries its feature layout and its training
config: the evaluation turns on the optional features the policy was trained with, and names
the settings that differ from the ones it was trained under, so the report says so.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rfusion_jax.config import Config, EvalConfig, load_config, with_pre_field_values
from rfusion_jax.fusion.features import DOP_MAP, NOISE_FEATURES, STOP_FEATURES, VALID_MAP
from rfusion_jax.runtime.policy import load_policy

SHIPPED_POLICY = "dop-h200"  # the default eval.policy: reports/paper/'s RFusion policy
DRIFT_SECTIONS = ("env", "fusion", "rf", "camera", "tool")  # compared by :func:`config_drift`


def resolve_policy_file(path: str | Path) -> Path:
    """A policy ``.npz``, or a run folder holding ``policy.npz``; an actionable error if none.
    A relative path not found from the working directory is looked up in the checkout (the
    shipped ``policies/...`` that ``configs/eval/paper.yaml`` names)."""
    p = Path(path)
    shipped = Path(__file__).resolve().parents[2] / p
    if not p.exists() and not p.is_absolute() and shipped.exists():
        p = shipped
    if p.is_dir():
        p = p / "policy.npz"
    if not p.exists():
        raise FileNotFoundError(
            f"no policy at {path}: train one (`rfusion train --config configs/train/paper.yaml`) "
            "and pass its run folder or policy.npz as eval.policy (eval.policy_rf_only for the "
            "RL-no-vision ablation, trained with train.feature_mask=rf_only)"
        )
    return p


def policy_path(eval_cfg: EvalConfig) -> str:
    """``eval.policy``, else the shipped policy the committed report evaluates; an actionable
    error, before any work, when there is none (:func:`resolve_policy_file`)."""
    return str(resolve_policy_file(eval_cfg.policy or f"policies/{SHIPPED_POLICY}"))


def match_feature_layout(cfg: Config, policy_path: str) -> tuple[Config, str | None]:
    """``cfg`` with the env's optional features (``env.stop_features``,
    ``env.valid_features``, ``env.dop_features``) on where the RFusion policy was trained
    with them, and a note saying so; other policies (layout 1) then read the leading
    features, which the longer layouts keep as they are (``policies.load_q``)."""
    meta = load_policy(resolve_policy_file(policy_path)).meta
    names = {str(x[0]) for x in (meta.get("feature_layout") or {}).get("layout", [])}
    flags = {
        "stop_features": STOP_FEATURES[0][0],
        "valid_features": VALID_MAP,
        "dop_features": DOP_MAP,
        "noise_features": NOISE_FEATURES[0][0],
    }
    turn = [k for k, name in flags.items() if name in names and not getattr(cfg.env, k)]
    if not turn:
        return cfg, None
    env = dataclasses.replace(cfg.env, **dict.fromkeys(turn, True))
    on = " and ".join(f"env.{k}" for k in turn)
    version = int((meta.get("feature_layout") or {}).get("version", 1))
    return dataclasses.replace(cfg, env=env), (
        f"The RFusion policy was trained on feature layout {version} ({on}): the evaluation "
        f"turned {on} on."
    )


def config_drift(cfg: Config, meta: dict) -> list[str]:
    """Sections whose values differ between the policy's training config (``meta``, a policy
    file's metadata) and ``cfg``: ``"section: key, key"`` each."""
    tc = with_pre_field_values(meta.get("config") or {})
    now = cfg.to_dict()
    base = load_config().to_dict()  # a key newer than the policy file holds its default there
    out = []
    for sec in DRIFT_SECTIONS:
        if sec not in tc:
            continue
        keys = sorted(k for k in now[sec] if tc[sec].get(k, base[sec].get(k)) != now[sec][k])
        if keys:
            out.append(f"{sec}: {', '.join(keys)}")
    return out


__all__ = [
    "SHIPPED_POLICY",
    "resolve_policy_file",
    "policy_path",
    "match_feature_layout",
    "config_drift",
]
