"""``rfusion bench NAME``: run one benchmark, which writes ``bench/results/NAME-DEVICE.json``.

:data:`BENCHES` names each benchmark's module as a string: only the one asked for is imported.
"""

from __future__ import annotations

import argparse
import importlib

from rfusion_jax.cli.arguments import check_out_dir
from rfusion_jax.config import Config

#: benchmark name -> module with ``main(cfg, args)``
BENCHES: dict[str, str] = {
    "world": "rfusion_jax.bench.world",
    "sensors": "rfusion_jax.bench.sensors",
    "env": "rfusion_jax.bench.env",
    "train": "rfusion_jax.bench.train",
    "sweep": "rfusion_jax.bench.sweep",
    "fusion": "rfusion_jax.bench.fusion",
    "runtime": "rfusion_jax.bench.runtime",
}


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=sorted(BENCHES), help="which benchmark")
    p.add_argument("--out", default="bench/results", help="folder for the JSON result")
    p.add_argument("--quick", action="store_true", help="small sizes (CPU smoke run)")


def main(cfg: Config, args: argparse.Namespace) -> int:
    check_out_dir(args.out, "--out", "rfusion bench")  # now, not after the run with its JSON
    return int(importlib.import_module(BENCHES[args.name]).main(cfg, args) or 0)
