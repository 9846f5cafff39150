"""``python -m rfusion_jax``: the package runs as the ``rfusion`` command (rfusion_jax/__main__.py)
and exits with the command's code."""

import subprocess
import sys
from pathlib import Path

from rfusion_jax.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rfusion_jax", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_python_m_rfusion_jax_lists_the_commands_and_passes_the_exit_code():
    r = _run("--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: rfusion")
    for name in COMMANDS:
        assert name in r.stdout, name
    r = _run("config", "world.no_such_key=1")  # a config error: the command's own code, 2
    assert r.returncode == 2 and "config error" in r.stderr, (r.returncode, r.stderr)


def test_the_code_version_is_read_once_per_process(monkeypatch):
    """A long run names the commit it started with: the checkout is read on the first ask
    only (``rfusion``'s entry point asks at start), and ``RFUSION_COMMIT`` still overrides."""
    from rfusion_jax import common

    reads = []
    monkeypatch.setattr(common, "_COMMIT", [])
    monkeypatch.setattr(common, "_read_commit", lambda: reads.append(1) or "abc123def4567-dirty")
    monkeypatch.delenv("RFUSION_COMMIT", raising=False)
    assert common.git_commit() == "abc123def4567-dirty"
    monkeypatch.setattr(common, "_read_commit", lambda: "moved-on")  # the checkout moves on
    assert common.git_commit() == "abc123def4567-dirty" and reads == [1]
    assert common.git_commit(short=True) == "abc123def4-dirty"
    monkeypatch.setenv("RFUSION_COMMIT", "given")
    assert common.git_commit() == "given"
