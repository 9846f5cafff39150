"""training/tensorboard.py: the events file a training run writes beside metrics.jsonl, read
back by this module's reader (both CRCs of every record checked) and by tensorboardX's protobuf
classes or TensorBoard's own EventAccumulator where they are installed; a run of
``run_training`` on a stand-in trainer (no JAX compile) writes it, and a resumed run keeps the
events of the chunks its checkpoint holds, as metrics.jsonl does."""

import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rfusion_jax.config import load_config
from rfusion_jax.training import tensorboard as tb
from rfusion_jax.training.curves import read_metrics
from rfusion_jax.training.train import run_training


def _only_file(folder: Path) -> Path:
    files = sorted(folder.glob("events.out.tfevents.*"))
    assert len(files) == 1, files
    return files[0]


def test_crc32c_and_the_record_framing():
    assert tb.crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    assert tb.crc32c(b"") == 0
    rec = tb.frame(b"abc")
    assert struct.unpack("<Q", rec[:8])[0] == 3 and rec[12:15] == b"abc" and len(rec) == 19


def test_writer_round_trip_and_a_flipped_byte_is_caught(tmp_path):
    w = tb.ScalarWriter(tmp_path / "tb")
    w.add(768, {"loss": 0.25, "return": -1.5}, wall_time=1000.5)
    w.add_record(
        {"chunk": 1, "env_steps": 1536, "loss": 0.125, "return_per_agent": [1.0, 2.0], "x": "no"}
    )
    path = _only_file(tmp_path / "tb")
    ev = tb.read_events(path)
    assert ev[0]["file_version"] == tb.FILE_VERSION and ev[0]["scalars"] == {}
    assert ev[1] == {
        "wall_time": 1000.5,
        "step": 768,
        "file_version": None,
        "scalars": {"loss": 0.25, "return": -1.5},
    }
    assert ev[2]["step"] == 1536
    assert ev[2]["scalars"] == {"loss": 0.125, "return_per_agent/0": 1.0, "return_per_agent/1": 2.0}
    raw = bytearray(path.read_bytes())
    raw[-6] ^= 0x01  # inside the last record's data
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="record 2 at byte .*data CRC mismatch"):
        tb.read_events(path)
    path.write_bytes(bytes(raw[:-3]))
    with pytest.raises(ValueError, match="record 2 .*ends in its data"):
        tb.read_events(path)


def test_scalars_skip_the_step_keys_bools_and_non_finite_values():
    rec = {"chunk": 0, "env_steps": 5, "a": 1, "b": True, "c": float("nan"), "d": [0.5, None]}
    assert tb.scalars_of(rec) == {"a": 1.0, "d/0": 0.5}


def test_events_decode_with_the_protobuf_classes_of_tensorboardx_or_tensorboard(tmp_path):
    """An independent decoder of the same Event proto: tensorboardX's generated classes, or
    TensorBoard's EventAccumulator (each part skipped where its package is missing)."""
    w = tb.ScalarWriter(tmp_path)
    for step in (10, 20, 30):
        w.add(step, {"train/return": step / 10.0, "loss": 1.0 / step})
    checked = 0
    try:
        from tensorboardX.proto import event_pb2
    except ImportError:
        event_pb2 = None
    if event_pb2 is not None:
        events = [event_pb2.Event.FromString(d) for d in tb.read_records(w.path)]
        assert events[0].file_version == tb.FILE_VERSION
        got = [(e.step, {v.tag: v.simple_value for v in e.summary.value}) for e in events[1:]]
        assert [s for s, _ in got] == [10, 20, 30]
        assert got[2][1]["train/return"] == 3.0 and got[1][1]["loss"] == np.float32(1 / 20)
        checked += 1
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:
        EventAccumulator = None
    if EventAccumulator is not None:
        acc = EventAccumulator(str(tmp_path))
        acc.Reload()
        vals = acc.Scalars("train/return")
        assert [v.step for v in vals] == [10, 20, 30] and vals[-1].value == 3.0
        checked += 1
    if not checked:
        pytest.skip("neither tensorboardX nor tensorboard is installed")


class _StandIn:
    """The trainer interface ``run_training`` drives (``agents.program.QProgram``), without
    JAX: the state is a counter, each chunk's metrics a function of it."""

    n_agents = 1
    state_sharding = None

    def __init__(self, n_chunks: int):
        self.sizes = SimpleNamespace(n_chunks=n_chunks, env_steps_per_chunk=8, total_env_steps=0)
        self.sizes.total_env_steps = 8 * n_chunks

    def default_hparams(self):
        return None

    def init(self, keys, hp):
        return {"c": np.zeros((), np.int32)}

    def run_chunk(self, st):
        c = int(st["c"]) + 1
        m = {
            "loss": np.full((1, 4), 1.0 / c, np.float32),
            "q_mean": np.full((1, 4), 0.5, np.float32),
            "epsilon": np.full((1, 4), 0.1, np.float32),
            "episodes": np.full((1, 4), 1.0),
            "n_updates": np.full((1, 4), c),
            "return_sum": np.full((1, 4), float(c)),
            "finite": np.ones((1, 4), bool),
            "params_finite": np.ones((1, 4), bool),
        }
        return {"c": np.asarray(c, np.int32)}, m


def test_a_training_run_writes_its_metrics_as_scalars_and_a_resume_keeps_them_aligned(tmp_path):
    cfg = load_config(overrides=["train.eval_episodes=0", "train.checkpoint_every=2"])
    out = tmp_path / "run"
    run_training(cfg, None, out, trainer=_StandIn(5), max_chunks=3)  # killed after chunk 3
    ev = tb.read_events(_only_file(out / "tb"))[1:]
    assert [e["step"] for e in ev] == [8, 16, 24]
    assert ev[2]["scalars"]["loss"] == np.float32(1 / 3) and ev[2]["scalars"]["return"] == 3.0
    # the checkpoint holds chunk 2: the resumed run redoes chunk 3, and tb/ drops its first try
    run_training(cfg, None, out, trainer=_StandIn(5), resume=True, max_chunks=2)
    recs = read_metrics(out / "metrics.jsonl")
    ev = tb.read_events(_only_file(out / "tb"))
    assert ev[0]["file_version"] == tb.FILE_VERSION
    assert [e["step"] for e in ev[1:]] == [r["env_steps"] for r in recs] == [8, 16, 24, 32]
    for e, r in zip(ev[1:], recs, strict=True):
        assert e["scalars"] == {k: np.float32(v) for k, v in tb.scalars_of(r).items()}
    off = cfg.replace(train=cfg.train.__class__(**{**vars(cfg.train), "tensorboard": False}))
    run_training(off, None, tmp_path / "off", trainer=_StandIn(2), max_chunks=1)
    assert not (tmp_path / "off" / "tb").exists()
