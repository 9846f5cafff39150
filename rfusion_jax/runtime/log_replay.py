"""``rfusion replay LOG.mcap``: re-run a logged run offline and check that it decides the same.

A run's ``log.mcap`` (:class:`rfusion_jax.runtime.log.RunLog`) holds its resolved config and
policy path (metadata), a ``/backend/trial_start`` record per trial (its seed), every device call
the loop made with what it answered (``/backend/<method>``, the recorder) and the loop's own
events (``/vantage_point``, ``/relocalize``, ``/grasp``, ``/rfid_check``). For each trial,
:func:`replay_log` runs :func:`rfusion_jax.runtime.loop.retrieve` again under that config,
policy and seed on a :class:`~rfusion_jax.runtime.backends.playback.ReplayBackend` of the trial's
records, and checks, as it goes:

* every device call: the same method in the same order, the same arguments (the poses sent,
  the grasp asked for: floats within ``atol``, 1e-6 m or rad by default);
* every loop event, as it is logged: the same kind in the same order (each vantage point's
  move-or-stop, each re-localization, grasp and RFID verdict: the run's decisions), integers
  and booleans exactly, floats (estimates, ranges, SNR, grasp qualities) within ``atol`` +
  ``rtol`` · |logged| (1e-6 and 1e-5 by default);
* that the trial makes no fewer calls and events than the log holds.

The first difference raises :class:`~rfusion_jax.runtime.backends.playback.Divergence` (trial,
where, what, logged vs re-run). Nothing needs ground truth, so twin and robot logs replay
alike. A log cut short (a killed run) replays up to its last record: the trial it ends in is
reported as replayed in part. No JAX import.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

from rfusion_jax.config import Config, config_from_json
from rfusion_jax.runtime.backends.playback import (
    Divergence,
    EndOfRecord,
    RecordedCall,
    ReplayBackend,
    Tolerance,
    first_difference,
)
from rfusion_jax.runtime.log import finite_json, read_log
from rfusion_jax.runtime.loop import retrieve
from rfusion_jax.runtime.policy import Policy, load_policy

#: the events ``runtime/loop.py`` logs (its decisions); the re-run's own kinds are checked too
LOOP_EVENTS = ("vantage_point", "relocalize", "grasp", "rfid_check")
#: the loop-event keys that say when and which trial, not what was decided
NOT_COMPARED = ("event", "trial", "time_ns", "viz")  # viz: the 3-D panel's arrays, not logged
DEFAULT_TOLERANCE = Tolerance(atol=1e-6, rtol=1e-5)


class LoggedTrial(NamedTuple):
    """One trial of a log: its ``/backend/trial_start`` record, its device calls in call
    order and its loop events in log order (each with ``event``, its kind)."""

    start: dict
    calls: list[RecordedCall]
    events: list[dict]
    ended: bool = False  # the log holds its /backend/trial_end: the trial is complete in it


class ReplayResult(NamedTuple):
    trials: int  # trials replayed
    decisions: int  # loop events checked (vantage points, re-localizations, grasps, checks)
    calls: int  # device calls checked
    partial: list[int]  # trials the log ends in before they finish (replayed that far)
    truncated: bool  # the file was cut (read_log recovered what it could)


def logged_trials(messages: list[tuple[str, dict]]) -> dict[int, LoggedTrial]:
    """The log's messages grouped by trial (see :class:`LoggedTrial`)."""
    starts: dict[int, dict] = {}
    calls: dict[int, list[RecordedCall]] = defaultdict(list)
    events: dict[int, list[dict]] = defaultdict(list)
    kinds = {"/" + k for k in LOOP_EVENTS}
    ended: set[int] = set()
    for topic, msg in messages:
        if topic == "/backend/trial_start":
            starts[int(msg["trial"])] = msg
        elif topic == "/backend/trial_end":
            ended.add(int(msg["trial"]))
        elif topic.startswith("/backend/"):
            rec = RecordedCall(
                int(msg["call"]), topic[len("/backend/") :], msg.get("args", {}), msg["result"]
            )
            calls[int(msg["trial"])].append(rec)
        elif topic in kinds and "trial" in msg:
            events[int(msg["trial"])].append({**msg, "event": topic[1:]})
    trials = sorted(set(starts) | set(calls) | set(events))
    return {
        t: LoggedTrial(
            starts.get(t, {}),
            sorted(calls[t], key=lambda c: c.call),
            list(events.get(t, [])),
            t in ended,
        )
        for t in trials
    }


def _meta_value(metadata: dict, key: str) -> Any:
    """``key`` of the log's metadata (:func:`~rfusion_jax.runtime.log.read_log`'s): at the
    top level (``config``) or in the run's meta (``run``: ``policy``, ``seed``...)."""
    if key in metadata:
        return metadata[key]
    run = metadata.get("run")
    return run.get(key) if isinstance(run, dict) else None


def log_config(metadata: dict, path: str | Path) -> Config:
    """The resolved config the run logged (keys added to the schema since read as that code
    ran them, as for any artifact)."""
    raw = _meta_value(metadata, "config")
    if raw is None:
        raise ValueError(f"{path} carries no config in its metadata: was it written by RunLog?")
    return config_from_json(raw if isinstance(raw, str) else json.dumps(raw))


def log_policy(metadata: dict, path: str | Path, policy_path: str | Path | None) -> Policy:
    """``policy_path``, else the policy the log names; a clear error when neither is there."""
    named = _meta_value(metadata, "policy")
    p = Path(policy_path) if policy_path else (Path(named) if named else None)
    if p is None:
        raise ValueError(f"{path} names no policy: pass --policy FILE (the run's policy.npz)")
    if not p.exists():
        how = "--policy" if policy_path else f"the policy {path} names"
        raise FileNotFoundError(
            f"{how}: {p} is not there; pass --policy FILE with the run's policy.npz"
        )
    return load_policy(p)


def _label(kind: str, count: int) -> str:
    return f"{kind.replace('_', ' ')} {count}"


def replay_trial(
    cfg: Config,
    policy: Policy,
    trial: int,
    logged: LoggedTrial,
    tol: Tolerance = DEFAULT_TOLERANCE,
    last: bool = False,
) -> tuple[int, int, bool]:
    """Re-run one trial against its records (module docstring); ``(events checked, calls
    checked, complete)``. ``last``: the log's last trial, which (without its
    ``/backend/trial_end``) a cut log (or a run stopped
    mid-trial) may end inside: when its calls and events have all been matched and the
    re-run goes on, the replay ends there instead of diverging."""
    last = last and not logged.ended  # a trial the log holds to its end may not go on
    if "seed" not in logged.start:
        raise ValueError(f"trial {trial} has no /backend/trial_start record with its seed")
    backend = ReplayBackend(trial, logged.calls, tol)
    todo = list(logged.events)
    counts: dict[str, int] = defaultdict(int)
    checked = 0

    def log(e: dict) -> None:
        nonlocal checked
        kind = str(e["event"])
        where = _label(kind, counts[kind] + 1)
        if not todo:
            if last and not backend.remaining:  # the log ends here (cut, or the run stopped)
                raise EndOfRecord(trial, backend.next, f"the {kind} event")
            raise Divergence(trial, where, "the loop event", "(the log has no more)", kind)
        want = todo.pop(0)
        if want["event"] != kind:
            raise Divergence(trial, where, "the loop event", want["event"], kind)
        mine = finite_json({k: v for k, v in e.items() if k not in NOT_COMPARED})
        theirs = {k: want.get(k, "(missing)") for k in mine}
        d = first_difference(theirs, mine, tol)
        if d is not None:
            raise Divergence(trial, where, f"{kind}.{d[0]}", d[1], d[2])
        counts[kind] += 1
        checked += 1
        backend.step = "after " + where  # the calls that follow

    try:
        retrieve(cfg, policy, backend, seed=int(logged.start["seed"]), log=log)
    except EndOfRecord as e:
        if not last or todo:  # events left: the re-run missed some before this call
            raise Divergence(
                trial, backend.step, "the device calls", f"{e.calls} in the log", f"{e.method} more"
            ) from None
        return checked, backend.next, False
    if backend.remaining:
        nxt = backend.remaining[0]
        raise Divergence(
            trial,
            "at the trial's end",
            "the device calls",
            f"{len(backend.remaining)} more (next: call {nxt.call}, {nxt.method})",
            "none",
        )
    if todo:
        raise Divergence(
            trial, "at the trial's end", "the loop events", f"{len(todo)} more", "none"
        )
    return checked, backend.next, True


def replay_log(
    path: str | Path,
    policy_path: str | Path | None = None,
    trial: int | None = None,
    tol: Tolerance = DEFAULT_TOLERANCE,
) -> ReplayResult:
    """Replay every trial of the log at ``path`` (or only ``trial``) with its config and
    policy (or ``policy_path``); raises :class:`Divergence` at the first difference."""
    lr = read_log(path)
    cfg = log_config(lr.metadata, path)
    policy = log_policy(lr.metadata, path, policy_path)
    trials = logged_trials(lr.messages)
    if not trials:
        raise ValueError(f"{path} holds no recorded trial (no /backend/ records)")
    if trial is not None and trial not in trials:
        raise ValueError(f"{path} has no trial {trial} (it has {min(trials)}..{max(trials)})")
    chosen = [trial] if trial is not None else sorted(trials)
    n_events = n_calls = 0
    partial = []
    for t in chosen:
        ev, calls, complete = replay_trial(cfg, policy, t, trials[t], tol, last=t == max(trials))
        n_events, n_calls = n_events + ev, n_calls + calls
        if not complete:
            partial.append(t)
    return ReplayResult(len(chosen), n_events, n_calls, partial, bool(lr.truncated))


__all__ = [
    "LOOP_EVENTS",
    "DEFAULT_TOLERANCE",
    "LoggedTrial",
    "ReplayResult",
    "logged_trials",
    "log_config",
    "log_policy",
    "replay_trial",
    "replay_log",
]
