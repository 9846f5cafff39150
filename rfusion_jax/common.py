"""Small shared helpers that import nothing heavy: artifact metadata, bench JSON, progress bars.

JAX is imported lazily, only by :func:`device_name` when asked for the accelerator.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Protocol

from rfusion_jax import __version__

# Paths whose edits do not change what the code computes (a run's commit stays clean).
_NOT_CODE = ("bench/results", "reports", "policies", "docs", "README.md", "tests")
_ARTIFACTS = tuple(f":(top,exclude){d}" for d in _NOT_CODE)


_IMPORTED_AT = time.time()  # the fallback start of the process where /proc is not there


def process_wall_s() -> float:
    """Seconds since this process started (Linux: from /proc; elsewhere: since this module was
    imported), so a run's wall time includes imports, bank building and compilation."""
    try:
        ticks = os.sysconf("SC_CLK_TCK")
        start = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19]) / ticks
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start)
    except (OSError, ValueError, IndexError):
        return time.time() - _IMPORTED_AT


def command_line(argv: list[str] | None = None) -> str:
    """The command as a user would type it: ``rfusion`` + ``argv`` (the CLI's arguments), or
    this process's own command line (``rfusion ...`` when it runs the CLI)."""
    if argv is not None:
        argv = ["rfusion", *argv]
    else:
        argv = list(sys.argv)
        if argv and (argv[0].endswith("__main__.py") or Path(argv[0]).name == "rfusion"):
            argv = ["rfusion", *argv[1:]]
    return " ".join(a if a and all(c not in a for c in " '\\\"$") else repr(a) for a in argv)


_COMMIT: list[str] = []  # the checkout's version when this process first asked (see below)


def git_commit(short: bool = False) -> str:
    """The code version: git sha of the checkout (``unknown`` outside a git checkout), read
    once per process, so a long run's artifacts name the code it started with even if the
    checkout moves on meanwhile (``rfusion``'s entry point asks at start).
    ``RFUSION_COMMIT`` overrides it (a copied tree whose .git is not the commit it holds)."""
    if os.environ.get("RFUSION_COMMIT"):
        return os.environ["RFUSION_COMMIT"]
    if not _COMMIT:
        _COMMIT.append(_read_commit())
    sha = _COMMIT[0]
    if short and sha != "unknown":
        return sha.removesuffix("-dirty")[:10] + ("-dirty" if sha.endswith("-dirty") else "")
    return sha


def _read_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        sha = out.stdout.strip()
        if out.returncode != 0 or not sha:
            return "unknown"
        dirty = subprocess.run(  # code changes only: a run that rewrites its own committed
            # artifact (bench/results, reports, policies) leaves the code it ran clean
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)", *_ARTIFACTS],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


class ResolvedConfig(Protocol):
    """What :func:`artifact_meta` needs of a config (``rfusion_jax.config.Config``, which this
    bottom-layer module does not import): its resolved values as a dict."""

    def to_dict(self) -> dict: ...


def artifact_meta(cfg: ResolvedConfig | dict | None = None, **extra: Any) -> dict:
    """What every artifact carries: code version, commit, date and the resolved config
    (``cfg.to_dict()``, or ``cfg`` itself when it is a dict already)."""
    meta = {
        "package": "rfusion_jax",
        "version": __version__,
        "commit": git_commit(),
        "date": now_iso(),
    }
    if cfg is not None:
        meta["config"] = cfg if isinstance(cfg, dict) else cfg.to_dict()
    meta.update(extra)
    return meta


def device_name() -> str:
    """Name of the first JAX device: the GPU's product name, or the CPU model and core count."""
    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        cpu = platform.processor() or platform.machine()
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        return f"CPU {cpu} ({os.cpu_count()} cores)"
    return getattr(d, "device_kind", str(d))


def device_slug(name: str | None = None) -> str:
    """Short device tag for file names: h100, h200, a100, cpu2 ..."""
    name = device_name() if name is None else name
    low = name.lower()
    for tag in ("h200", "h100", "a100", "l40", "a10", "v100", "t4", "4090", "3090"):
        if tag in low:
            return tag
    if low.startswith("cpu"):
        return f"cpu{os.cpu_count()}"
    return "".join(c for c in low if c.isalnum())[:12] or "device"


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """Write a file so a crash never leaves half of it: temp file in the same folder, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, mode) as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def package_versions() -> dict:
    """Versions of the packages whose numbers a benchmark depends on (absent ones omitted)."""
    from importlib import metadata

    out = {"python": sys.version.split()[0]}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_bench(
    name: str,
    figures: dict,
    ratios: dict,
    config: dict,
    out_dir: str | Path = "bench/results",
    device: str | None = None,
    extra: dict | None = None,
) -> Path:
    """Write ``bench/results/NAME-DEVICE.json``: the device, commit, config, figures and the
    ratios against a reference measured in the same run."""
    device = device_name() if device is None else device
    doc = {
        "benchmark": name,
        "device": device,
        "commit": git_commit(),
        "date": now_iso(),
        "versions": package_versions(),
        "config": config,
        "figures": {k: float(v) for k, v in figures.items()},
        "ratios": {k: float(v) for k, v in ratios.items()},
    }
    if extra:
        doc["extra"] = extra
    path = Path(out_dir) / f"{name}-{device_slug(device)}.json"
    atomic_write(path, json.dumps(doc, indent=1) + "\n")
    return path


def print_table(title: str, rows: list[tuple]) -> None:
    """A readable two-column table (rich when available)."""
    try:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=title)
        t.add_column("figure")
        t.add_column("value", justify="right")
        for k, v in rows:
            t.add_row(str(k), f"{v:,.4g}" if isinstance(v, float) else str(v))
        Console().print(t)
    except ImportError:  # pragma: no cover
        print(title)
        for k, v in rows:
            print(f"  {k:40s} {v}")


def progress(
    it: Iterable, total: int | None = None, desc: str = "", disable: bool | None = None
) -> Iterator:
    """A progress bar over ``it`` (tqdm); silenced by RFUSION_NO_PROGRESS=1."""
    from tqdm.auto import tqdm

    if disable is None:
        disable = os.environ.get("RFUSION_NO_PROGRESS", "") == "1"
    return iter(tqdm(it, total=total, desc=desc, disable=disable, dynamic_ncols=True))


def enable_compilation_cache(path: str | None = None) -> None:
    """Turn on JAX's persistent compilation cache (compile time dominates on CPU)."""
    import jax

    path = (
        path
        or os.environ.get("RFUSION_JAX_CACHE")
        or str(Path.home() / ".cache" / "rfusion_jax" / "jax")
    )
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except Exception:  # pragma: no cover - older/newer jax without these flags
        pass


def flat_keys(d: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config dict as ``{dotted key: value}`` (lists kept as values)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_keys(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_keys(old: dict, new: dict) -> list[str]:
    """``key=old→new`` for every dotted key whose value differs between two flat dicts."""
    return [
        f"{k}={old.get(k, '—')!r}→{new.get(k, '—')!r}"
        for k in sorted(set(old) | set(new))
        if old.get(k) != new.get(k)
    ]


def unwritable_reason(folder: Path) -> str | None:
    """Why ``folder`` cannot take a command's output, or None when it can. The folder is made
    if missing and a probe file is written, synced and removed, so a full disk shows now, not
    when the results are written at the end."""
    if folder.exists() and not folder.is_dir():
        return "it is a file"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=folder)
        try:
            os.write(fd, b"rfusion write check\n")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        return str(e.strerror or e)
    return None
