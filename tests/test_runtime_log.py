"""runtime/log.py and backends/record.py: the Foxglove-native run log of a twin run, decoded
channel by channel through its schemas; the transform chain and the depth images; the layout's
topics; a log cut at 50 % and 90 % and a run killed with SIGKILL, read up to the damage; the
recorder's lossless arrays."""

import base64
import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from rfusion_jax.config import load_config
from rfusion_jax.geometry import antenna_positions, camera_pose, intrinsics_of
from rfusion_jax.runtime import foxglove as fx
from rfusion_jax.runtime.backends.record import CALLS
from rfusion_jax.runtime.log import (
    TruncatedLogWarning,
    decode_array,
    decode_arrays,
    encode_array,
    log_channels,
    read_log,
    read_mcap,
)
from rfusion_jax.runtime.policy import load_policy
from rfusion_jax.runtime.run_options import RunOptions
from rfusion_jax.runtime.twin_run import run_on_twin
from rfusion_jax.world.bank import save_bank
from rfusion_jax.world.build import build_bank

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "policies" / "dop-h200" / "policy.npz"
LAYOUT = ROOT / "docs" / "foxglove" / "layout.json"


@pytest.fixture(scope="module")
def twin_log(tmp_path_factory):
    """Two retrievals of the shipped policy on a one-scene bank: (cfg, bank path, run folder,
    the whole log read back)."""
    d = tmp_path_factory.mktemp("twin_log")
    policy = load_policy(POLICY)
    cfg = load_config(data=policy.meta["config"], overrides=["world.backend=mujoco_c"])
    bank = save_bank(d / "bank", build_bank(cfg, 1, seed=5, eval=True, progress=False), cfg)
    assert run_on_twin(cfg, policy, RunOptions(POLICY, 2, 0, bank=bank), d / "run") == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedLogWarning)  # a finished log is whole
        log = read_log(d / "run" / "log.mcap")
    return cfg, bank, d / "run", log


# ------------------------------------------------------- a JSON-schema check, strict or not

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _is(v, t: str) -> bool:
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    return isinstance(v, _TYPES[t])


def check(v, s: dict, strict: bool, at: str = "$") -> None:
    """``v`` against the schema ``s`` (the keywords the log's schemas use). ``strict``: every
    declared property must be present and no other (how the log fills Foxglove's schemas)."""
    if "anyOf" in s or "oneOf" in s:
        errs = []
        for sub in s.get("anyOf", s.get("oneOf")):
            try:
                check(v, sub, strict, at)
                return
            except AssertionError as e:
                errs.append(str(e))
        raise AssertionError(f"{at}: {v!r} matches none of {errs}")
    if "const" in s:
        assert v == s["const"], f"{at}: {v!r} != {s['const']!r}"
    if "type" in s:
        types = s["type"] if isinstance(s["type"], list) else [s["type"]]
        assert any(_is(v, t) for t in types), f"{at}: {v!r} is not {types}"
    if "minimum" in s and _is(v, "number"):
        assert v >= s["minimum"], f"{at}: {v} < {s['minimum']}"
    if "maximum" in s and _is(v, "number"):
        assert v <= s["maximum"], f"{at}: {v} > {s['maximum']}"
    if s.get("contentEncoding") == "base64":
        base64.b64decode(v, validate=True)
    if isinstance(v, dict) and "properties" in s:
        props = s["properties"]
        need = set(props) if strict else set(s.get("required", ()))
        assert need <= set(v), f"{at}: missing {sorted(need - set(v))}"
        if strict:
            assert set(v) <= set(props), f"{at}: undeclared {sorted(set(v) - set(props))}"
        for k, sub in props.items():
            if k in v:
                check(v[k], sub, strict, f"{at}.{k}")
    if isinstance(v, list) and "items" in s:
        assert len(v) >= s.get("minItems", 0) and len(v) <= s.get("maxItems", len(v)), at
        for i, x in enumerate(v):
            check(x, s["items"], strict, f"{at}[{i}]")


FOXGLOVE = {
    "/tf": "foxglove.FrameTransform",
    "/camera/depth": "foxglove.RawImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/fusion/candidates": "foxglove.PointCloud",
    "/fusion/centers": "foxglove.PointCloud",
    "/log": "foxglove.Log",
    **{
        f"/scene/{k}": "foxglove.SceneUpdate"
        for k in ("estimate", "range", "path", "attention", "grasp", "pile")
    },  # fmt: skip
}


def test_every_channel_decodes_through_its_schema(twin_log):
    cfg, bank, run, log = twin_log
    channels = log_channels(run / "log.mcap")
    topics = {t for t, _ in log.messages}
    assert set(FOXGLOVE) <= topics and {"/vantage_point", "/grasp", "/rfid_check"} <= topics
    assert {f"/backend/{m}" for m in CALLS} | {"/backend/trial_start", "/rf/reading"} <= topics
    for topic, name in FOXGLOVE.items():
        assert channels[topic].schema_name == name and channels[topic].message_encoding == "json"
    try:
        import jsonschema
    except ImportError:  # the checker above, not strict, stands in
        jsonschema = None
    validators = {}
    for topic, ch in channels.items():
        assert ch.schema is not None and ch.schema["title"] == ch.schema_name, topic
        assert ch.schema.get("properties") and ch.schema["type"] == "object", topic
        if jsonschema is not None:
            cls = jsonschema.validators.validator_for(ch.schema)
            cls.check_schema(ch.schema)  # a valid JSON schema
            validators[topic] = cls(ch.schema)
    for topic, msg in log.messages:
        if validators:
            validators[topic].validate(msg)
        check(msg, channels[topic].schema, strict=channels[topic].kind == "foxglove", at=topic)
    # the metadata: the resolved config, the run, the config and the policy's file attached
    assert log.metadata["config"] == cfg.to_dict()
    assert log.metadata["run"]["backend"] == "twin" and log.metadata["run"]["trials"] == 2
    assert set(log.metadata["attachments"]) == {"config.yaml", "policy.json"}
    # the loop's events, read back from their channels, are log.jsonl's lines
    lines = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert read_mcap(run / "log.mcap") == lines and len(lines) > 6
    vps = [m for t, m in log.messages if t == "/vantage_point"]
    assert all(v["stop"] == (v["action"] is None) for v in vps) and sum(v["stop"] for v in vps) == 2


def _frames(log, t_ns=None) -> dict:
    """The newest transform of each child frame (at or before ``t_ns``)."""
    out = {}
    for topic, m in log.messages:
        if topic == "/tf":
            t = m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"]
            if t_ns is None or t <= t_ns:
                out[m["child_frame_id"]] = m
    return out


def _matrix(m: dict) -> np.ndarray:
    x, y, z, w = (m["rotation"][k] for k in "xyzw")
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [m["translation"].get(k, 0.0) for k in "xyz"]
    return T


def test_transform_chain_and_depth_images(twin_log):
    cfg, bank, run, log = twin_log
    poses = [m for t, m in log.messages if t == "/backend/pose"]
    assert len(poses) > 5
    for rec in poses[:: max(1, len(poses) // 4)]:  # a few logged poses
        pos, yaw = decode_array(rec["result"]["pos_m"]), rec["result"]["yaw_rad"]
        f = _frames(log, rec["time_ns"])
        assert f["tool"]["parent_frame_id"] == "base" and f["base"]["parent_frame_id"] == "world"
        world_tool = _matrix(f["base"]) @ _matrix(f["tool"])
        cam_pos, cam_rot = camera_pose(np.float64(pos), np.float64(yaw), cfg.tool, np)
        T = world_tool @ _matrix(f["camera"])
        np.testing.assert_allclose(T[:3, 3], cam_pos, atol=1e-6)
        np.testing.assert_allclose(T[:3, :3], cam_rot, atol=1e-6)
        tx, rx = antenna_positions(np.float64(pos), np.float64(yaw), cfg.tool, np)
        np.testing.assert_allclose((world_tool @ _matrix(f["tx"]))[:3, 3], tx, atol=1e-6)
        np.testing.assert_allclose((world_tool @ _matrix(f["rx"]))[:3, 3], rx, atol=1e-6)
    rng = np.random.default_rng(0)  # the quaternions of any rotation (the spheroid's too)
    for q in rng.normal(size=(20, 4)):
        R = _matrix(
            {"rotation": dict(zip("xyzw", q / np.linalg.norm(q), strict=True)), "translation": {}}
        )
        back = {"rotation": fx.quaternion(R[:3, :3]), "translation": dict.fromkeys("xyz", 0)}
        np.testing.assert_allclose(_matrix(back), R, atol=1e-9)
    images = [m for t, m in log.messages if t == "/camera/depth"]
    recorded = [
        decode_array(m["result"]["depth"]) for t, m in log.messages if t == "/backend/depth"
    ]
    cals = [m for t, m in log.messages if t == "/camera/calibration"]
    w, h = int(cfg.camera.width), int(cfg.camera.height)
    assert len(images) == len(recorded) == len(cals) > 2
    for img, rec, cal in zip(images, recorded, cals, strict=True):
        assert (img["width"], img["height"], img["step"], img["encoding"]) == (w, h, 4 * w, "32FC1")
        assert img["frame_id"] == cal["frame_id"] == "camera"
        data = np.frombuffer(base64.b64decode(img["data"]), "<f4").reshape(h, w)
        np.testing.assert_array_equal(data, rec)  # the image the loop saw, bit for bit
        fx_, fy_, cx, cy = intrinsics_of(cfg.camera)
        # Foxglove's pixel centers are whole coordinates; geometry's are at u + 0.5
        assert cal["K"] == [fx_, 0.0, cx - 0.5, 0.0, fy_, cy - 0.5, 0.0, 0.0, 1.0]
        assert (cal["width"], cal["height"]) == (w, h)


def test_recorder_keeps_every_call_and_its_arrays_exactly(twin_log):
    cfg, bank, run, log = twin_log
    starts = [m for t, m in log.messages if t == "/backend/trial_start"]
    assert [s["trial"] for s in starts] == [0, 1] and [s["seed"] for s in starts] == [0, 1]
    calls = [(t, m) for t, m in log.messages if t.startswith("/backend/") and "call" in m]
    for trial in (0, 1):
        ks = [m["call"] for _, m in calls if m["trial"] == trial]
        assert ks == list(range(len(ks))) and len(ks) > 10  # every call, in order
    # each vantage point's reading is one of the recorded measurements, dtypes kept
    meas = [decode_arrays(m["result"]) for t, m in calls if t == "/backend/measure"]
    assert all(np.asarray(r["tx_m"]).dtype == np.float32 and r["tx_m"].shape == (3,) for r in meas)
    ranges = {float(r["range_m"]) for r in meas}
    vps = [m for t, m in log.messages if t == "/vantage_point"]
    assert all(v["range_m"] in ranges for v in vps)
    assert len([m for t, m in log.messages if t == "/rf/reading"]) == len(meas)
    pick = decode_arrays(next(m for t, m in calls if t == "/backend/pick")["args"])
    assert pick["grasp"]["grasp_m"].shape == (3,) and pick["lift_to_m"].dtype == np.float32
    for a in (np.float32(-np.inf), np.arange(6, dtype="<i8").reshape(2, 3).T, np.bool_(True)):
        b = decode_array(json.loads(json.dumps(encode_array(a))))
        assert np.asarray(b).dtype == np.asarray(a).dtype and np.array_equal(b, a)


def _layout_topics(layout: dict) -> set[str]:
    out = set()
    for key, panel in layout["configById"].items():
        kind = key.split("!")[0]
        if kind == "3D":
            out |= set(panel["topics"])
        elif kind == "Image":
            out |= {panel["imageMode"]["imageTopic"], panel["imageMode"]["calibrationTopic"]}
        elif kind == "Plot":
            out |= {p["value"].split(".")[0] for p in panel["paths"]}
        elif kind == "RosOut":
            out.add(panel["topicToRender"])
        else:
            raise AssertionError(f"the layout has a {kind} panel the test does not read")
    return out


def test_the_layout_names_only_topics_the_log_has(twin_log):
    log = twin_log[3]
    layout = json.loads(LAYOUT.read_text())
    named = _layout_topics(layout)
    assert {"/camera/depth", "/vantage_point", "/scene/estimate"} <= named
    assert named <= {t for t, _ in log.messages}, named - {t for t, _ in log.messages}


def test_a_log_cut_at_50_and_90_percent_reads_up_to_the_cut(twin_log, tmp_path):
    run, full = twin_log[2], twin_log[3]
    data = (run / "log.mcap").read_bytes()
    got = []
    for frac in (0.5, 0.9):
        cut = tmp_path / f"cut{int(100 * frac)}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.warns(TruncatedLogWarning, match="truncated or damaged after byte"):
            part = read_log(cut)
        assert part.truncated and part.metadata["config"] == full.metadata["config"]
        assert 0 < len(part.messages) < len(full.messages)
        assert part.messages == full.messages[: len(part.messages)]  # a prefix of the log
        got.append(len(part.messages))
    assert got[0] < got[1]


def test_a_twin_run_killed_mid_trial_keeps_its_log_up_to_the_kill(twin_log, tmp_path):
    bank = twin_log[1]
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "rfusion_jax", "run", "--policy", str(POLICY), "--bank",
           str(bank), "--trials", "200", "--out", str(out)]  # fmt: skip
    env = {**os.environ, "RFUSION_NO_PROGRESS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = []
    try:
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if (out / "log.mcap").exists():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", TruncatedLogWarning)
                    seen = read_log(out / "log.mcap").messages
                if any(t == "/vantage_point" for t, _ in seen):
                    break
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    with pytest.warns(TruncatedLogWarning):
        log = read_log(out / "log.mcap")
    assert log.truncated and log.messages[: len(seen)] == seen  # nothing lost since seen
    assert any(t == "/vantage_point" for t, _ in log.messages)
    assert log.metadata["run"]["trials"] == 200
    with pytest.warns(TruncatedLogWarning):
        events = read_mcap(out / "log.mcap")
    text = (out / "log.jsonl").read_text()
    lines = [json.loads(x) for x in text[: text.rfind("\n") + 1].splitlines()]
    assert events == lines[: len(events)]  # log.jsonl, flushed per event, holds at least those


def test_ctrl_c_ends_a_twin_run_with_its_trials_and_a_whole_log(twin_log, tmp_path):
    """SIGINT mid-run: exit status 130, summary.json holds the trials finished, and the log is
    closed (not truncated) with every event of those trials and of the interrupted one."""
    out = tmp_path / "interrupted"
    cmd = [sys.executable, "-m", "rfusion_jax", "run", "--policy", str(POLICY), "--bank",
           str(twin_log[1]), "--trials", "200", "--out", str(out)]  # fmt: skip
    env = {**os.environ, "RFUSION_NO_PROGRESS": "1"}
    proc = subprocess.Popen(
        cmd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        # Ctrl-C reaches the run even where the test runner ignores SIGINT (a worker)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.time() + 60
        while (
            time.time() < deadline and proc.poll() is None and not (out / "summary.json").exists()
        ):
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == 130
    done = json.loads((out / "summary.json").read_text())["trials"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", TruncatedLogWarning)
        log = read_log(out / "log.mcap")
    assert not log.truncated and 1 <= len(done) < 200
    logged = {m["trial"] for t, m in log.messages if t == "/vantage_point"}
    assert set(range(len(done))) <= logged <= set(range(len(done) + 1))
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert read_mcap(out / "log.mcap") == lines
