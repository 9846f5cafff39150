"""``rfusion replay``: a twin run's log and a robot run's (on the vendor fakes of
tests/hw_fakes.py) replay offline to the same decisions; a log with one recorded range or one
recorded move changed is caught at that step; a cut log replays up to its last record; a
policy that is not there is named."""

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from hw_fakes import FakeCell, FakeRobotiq, install

from rfusion_jax.cli import main
from rfusion_jax.config import load_config
from rfusion_jax.runtime.backends.playback import Divergence, Tolerance, first_difference
from rfusion_jax.runtime.log import (
    RunLog,
    TruncatedLogWarning,
    decode_array,
    encode_array,
    read_log,
)
from rfusion_jax.runtime.log_replay import LOOP_EVENTS, log_config, replay_log
from rfusion_jax.runtime.policy import load_policy
from rfusion_jax.world.bank import save_bank
from rfusion_jax.world.build import build_bank

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "dop-h200" / "policy.npz"


@pytest.fixture(scope="module")
def twin_log(tmp_path_factory):
    """Two trials of the shipped policy on one §7 scene of its world: the run's log.mcap."""
    tmp = tmp_path_factory.mktemp("replay")
    cfg = load_config(data=load_policy(POLICY).meta["config"], overrides=["world.backend=mujoco_c"])
    bank = save_bank(tmp / "bank-eval", build_bank(cfg, 1, seed=5, eval=True, progress=False), cfg)
    out = tmp / "run"
    rc = main(
        ["run", "--policy", str(POLICY), "--bank", str(bank), "--trials", "2", "--out", str(out)]
    )
    assert rc == 0
    return out / "log.mcap"


def _rewrite(src: Path, dst: Path, change=lambda topic, msg: msg, **meta) -> Path:
    """``src`` written again to ``dst``/log.mcap with ``change(topic, msg)`` applied to every
    loop event and backend record, and ``meta`` over the run's metadata."""
    lr = read_log(src)
    with RunLog(dst, log_config(lr.metadata, src), meta={**lr.metadata["run"], **meta}) as log:
        for topic, msg in lr.messages:
            msg = change(topic, dict(msg))
            if topic[1:] in LOOP_EVENTS:
                log.event({**msg, "event": topic[1:]})
            elif topic.startswith("/backend/"):
                log.record(topic, msg)
    return dst / "log.mcap"


def _nth(topic: str, trial: int, n: int, fn, valid_only: bool = False):
    """A ``change`` hook that hands the n-th ``topic`` record of ``trial`` (counting only valid
    readings with ``valid_only``) to ``fn``."""
    seen = [0]

    def change(t, msg):
        if t == topic and msg["trial"] == trial:
            if valid_only and not msg["result"]["valid"]:
                return msg
            if seen[0] == n:
                msg = fn(msg)
            seen[0] += 1
        return msg

    return change


def test_a_twin_run_replays_to_the_same_decisions(twin_log, capsys):
    lr = read_log(twin_log)
    events = [m for t, m in lr.messages if t[1:] in LOOP_EVENTS]
    calls = [m for t, m in lr.messages if t.startswith("/backend/") and "call" in m]
    assert {t for t, _ in lr.messages} >= {"/backend/trial_start", "/backend/move_to", "/grasp"}
    r = replay_log(twin_log)
    assert (r.trials, r.decisions, r.calls, r.partial) == (2, len(events), len(calls), [])
    assert main(["replay", str(twin_log)]) == 0
    assert f"replayed 2 trials, {len(events)} decisions, all equal" in capsys.readouterr().out
    assert main(["replay", str(twin_log), "--trial", "1"]) == 0


def test_a_robot_run_replays_without_ground_truth(tmp_path, monkeypatch, capsys):
    install(FakeCell(), monkeypatch.setitem)
    robotiq = FakeRobotiq()
    spec = {
        "arm": {"host": "10.0.0.1", "speed_m_s": 0.1, "accel_m_s2": 0.3, "base_m": None},
        "camera": {"serial": None, "width": 848, "height": 480, "fps": 30},
        "gripper": {"host": "127.0.0.1", "port": robotiq.port, "drop_m": [0.05, -0.45, 0.35]},
        "ranger": {"kind": "twin-rf", "tag_m": [0.45, 0.1, 0.05]},
    }
    (tmp_path / "robot.yaml").write_text(json.dumps(spec))  # JSON is YAML
    try:
        args = [
            "--robot",
            str(tmp_path / "robot.yaml"),
            "--trials",
            "1",
            "--yes",
            "eval.max_picks=1",
        ]
        out = tmp_path / "out"
        assert main(["run", "--policy", str(POLICY), "--out", str(out), *args]) == 0
    finally:
        robotiq.close()
    assert read_log(out / "log.mcap").metadata["run"]["backend"] == "robot"
    capsys.readouterr()
    assert main(["replay", str(out / "log.mcap")]) == 0
    assert "replayed 1 trial, " in capsys.readouterr().out


def test_a_changed_range_is_caught_at_its_vantage_point(twin_log, tmp_path):
    """Trial 1's third valid reading is 5 cm longer in the record than the loop logged it: the
    replay feeds the changed range to the loop, whose vantage point 3 then differs from the
    logged one (an invalid reading's range decides nothing, so changing one is no divergence)."""

    def longer(msg):
        r = msg["result"]
        r["range_m"] = encode_array(decode_array(r["range_m"]) + np.float32(0.05))
        return msg

    bad = _rewrite(twin_log, tmp_path, _nth("/backend/measure", 1, 2, longer, valid_only=True))
    with pytest.raises(Divergence) as e:
        replay_log(bad)
    assert e.value.trial == 1 and e.value.step == "vantage point 3"
    assert e.value.what == "vantage_point.range_m"
    assert abs(e.value.rerun - e.value.logged - 0.05) < 1e-5


def test_a_changed_move_is_caught_at_its_call(twin_log, tmp_path, capsys):
    def shifted(msg):
        msg["args"]["pos_m"] = encode_array(
            decode_array(msg["args"]["pos_m"]) + np.float32([0.01, 0, 0])
        )
        return msg

    after = [False]

    def change(topic, msg):  # the policy's move after trial 0's second vantage point
        if topic == "/vantage_point" and msg["trial"] == 0:
            after[0] = msg["n"] == 2
        elif topic == "/backend/move_to" and after[0]:
            after[0] = False
            return shifted(msg)
        return msg

    bad = _rewrite(twin_log, tmp_path, change)
    with pytest.raises(Divergence) as e:
        replay_log(bad)
    assert e.value.trial == 0 and e.value.what == "args.pos_m"
    assert e.value.step.startswith("after vantage point 2, call ") and "(move_to)" in e.value.step
    np.testing.assert_allclose(np.subtract(e.value.logged, e.value.rerun), [0.01, 0, 0], atol=1e-6)
    assert main(["replay", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "first divergence: trial 0, after vantage point 2" in err and "args.pos_m differs" in err
    # within the tolerance (1 cm < atol 2 cm) the shift passes
    assert main(["replay", str(bad), "--atol", "0.02"]) == 0


def test_a_cut_log_replays_up_to_its_last_record(twin_log, tmp_path):
    raw = twin_log.read_bytes()
    cut = tmp_path / "log.mcap"
    cut.write_bytes(raw[: len(raw) * 6 // 10])
    with pytest.warns(TruncatedLogWarning):
        r = replay_log(cut)
        kept = read_log(cut).messages
    assert r.truncated and len(r.partial) == 1 and r.decisions > 0
    assert r.calls == sum(t.startswith("/backend/") and "call" in m for t, m in kept)
    assert r.decisions == sum(t[1:] in LOOP_EVENTS for t, _ in kept)


def test_a_complete_trial_may_not_go_on_past_its_log(twin_log, tmp_path):
    """The last trial cut after its last loop event but WITH its /backend/trial_end: the
    re-run's further calls are a divergence; without the trial_end (a killed run) they are the
    log's end and the trial replays in part."""
    msgs = read_log(twin_log).messages
    last = max(m["trial"] for t, m in msgs if t == "/backend/trial_start")
    cut = max(i for i, (t, m) in enumerate(msgs) if t[1:] in LOOP_EVENTS and m["trial"] == last)
    keep = set(range(cut)) | {i for i, (t, _) in enumerate(msgs) if t == "/backend/trial_end"}
    seq = iter(range(len(msgs)))

    def drop(topic, msg, want_end=True):
        i = next(seq)
        if i in keep and (want_end or topic != "/backend/trial_end"):
            return msg
        return None

    def rewrite(dst, want_end):
        nonlocal seq
        seq = iter(range(len(msgs)))
        lr = read_log(twin_log)
        with RunLog(dst, log_config(lr.metadata, twin_log), meta=lr.metadata["run"]) as log:
            for topic, msg in lr.messages:
                msg = drop(topic, dict(msg), want_end)
                if msg is None:
                    continue
                if topic[1:] in LOOP_EVENTS:
                    log.event({**msg, "event": topic[1:]})
                elif topic.startswith("/backend/"):
                    log.record(topic, msg)
        return dst / "log.mcap"

    with pytest.raises(Divergence):
        replay_log(rewrite(tmp_path / "ended", True))
    r = replay_log(rewrite(tmp_path / "killed", False))
    assert r.partial == [last]


def test_a_missing_policy_is_named(twin_log, tmp_path, capsys):
    gone = tmp_path / "moved" / "policy.npz"
    log = _rewrite(twin_log, tmp_path / "log", policy=str(gone))
    assert main(["replay", str(log)]) == 1
    err = capsys.readouterr().err
    assert str(gone) in err and "pass --policy" in err
    assert main(["replay", str(log), "--policy", str(tmp_path / "nope.npz")]) == 1
    assert "nope.npz is not there" in capsys.readouterr().err
    shutil.copy(POLICY, tmp_path / "p.npz")
    assert main(["replay", str(log), "--policy", str(tmp_path / "p.npz")]) == 0


def test_first_difference_rules():
    tol = Tolerance(1e-6, 1e-5)
    assert first_difference({"a": [1.0, 2.0], "n": 3}, {"a": [1.0, 2.0000005], "n": 3}, tol) is None
    assert first_difference({"a": 100.0}, {"a": 100.0009}, tol) is None  # rtol
    assert first_difference({"n": 3}, {"n": 4}, tol) == ("n", 3, 4)  # integers exactly
    assert first_difference({"ok": True}, {"ok": False}, tol) == ("ok", True, False)
    assert first_difference({"x": None}, {"x": float("-inf")}, tol) is None  # JSON null
    assert first_difference({"x": 1.0}, {}, tol) == ("x", 1.0, "(missing)")
    assert first_difference({"v": [0.0, 1.0]}, {"v": [0.0, 1.1]}, tol) == (
        "v",
        [0.0, 1.0],
        [0.0, 1.1],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert first_difference(float("nan"), float("nan"), tol) is None
