"""``rfusion replay``: re-run a logged run offline and check it takes the same decisions.

    rfusion replay LOG.mcap [--policy P] [--trial N] [--atol A] [--rtol R]

The config is the one the log holds, the policy the one it names (or ``--policy``); the work
is :mod:`rfusion_jax.runtime.log_replay`. Exit status 0 when every trial replays equal, 1 at the
first divergence (printed: trial, where, what, logged vs re-run) or a bad log or policy.
"""

from __future__ import annotations

import argparse
import sys

from rfusion_jax.cli.arguments import Bounded
from rfusion_jax.config import Config, ConfigError
from rfusion_jax.runtime.backends.playback import Divergence, Tolerance
from rfusion_jax.runtime.log_replay import DEFAULT_TOLERANCE, replay_log


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG.mcap", help="a run's log.mcap (`rfusion run` writes it)")
    p.add_argument(
        "--policy", default=None, help="the run's policy (.npz); none: the one the log names"
    )
    p.add_argument(
        "--trial", type=int, action=Bounded, lo=0, default=None, help="replay only this trial"
    )
    p.add_argument(
        "--atol",
        type=float,
        action=Bounded,
        lo=0.0,
        default=DEFAULT_TOLERANCE.atol,
        help="a float agrees when |re-run - logged| <= atol (+ rtol * |logged| in the loop's "
        "events): m for poses and ranges, rad for yaws; the poses sent and the grasp asked for "
        "get atol alone. Actions, call order, counts and flags must be equal",
    )
    p.add_argument(
        "--rtol",
        type=float,
        action=Bounded,
        lo=0.0,
        default=DEFAULT_TOLERANCE.rtol,
        help="relative part of the tolerance on the loop events' floats (estimates, ranges, "
        "SNR, grasp qualities)",
    )


def main(cfg: Config, args: argparse.Namespace) -> int:
    """Replay ``args.log``; ``cfg`` is not used: the log's own config is."""
    if getattr(args, "config", None) or list(getattr(args, "overrides", None) or []):
        raise ConfigError(
            "rfusion replay runs under the config the log holds; it takes no --config or "
            "KEY=VALUE overrides"
        )
    tol = Tolerance(float(args.atol), float(args.rtol))
    try:
        r = replay_log(args.log, policy_path=args.policy, trial=args.trial, tol=tol)
    except Divergence as e:
        print(f"rfusion replay: {args.log}: first divergence: {e}", file=sys.stderr)
        return 1
    note = ""
    if r.partial:
        note = f" (the log ends inside trial {r.partial[0]}: replayed up to its last record)"
    print(
        f"replayed {r.trials} trial{'s' * (r.trials != 1)}, {r.decisions} decisions, all equal "
        f"({r.calls} device calls; |Δ| ≤ {tol.atol:g} + {tol.rtol:g}·|x|){note}"
    )
    return 0


__all__ = ["add_args", "main"]
