"""rfusion: train, evaluate and run RF-visual retrieval policies (RFusion, SenSys 2021).

Every subcommand takes ``--config FILE`` and dotted overrides (``world.n_objects=20``) and
hands the validated :class:`~rfusion_jax.config.Config` to ``main(cfg, args)`` of its own thin
module, ``rfusion_jax.cli.NAME``, which parses the command's arguments and prints; the work
lives in the layer that owns it. A command's module is imported only when that command runs,
so ``rfusion --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

from rfusion_jax.cli.arguments import UsageError
from rfusion_jax.common import git_commit
from rfusion_jax.config import ConfigError, load_config

#: command -> (module with ``main(cfg, args)`` and optionally ``add_args(parser)``, help). The
#: modules are named as strings and only the one that runs is imported, so ``rfusion --help``
#: loads no JAX and ``rfusion run`` stays on the NumPy runtime.
COMMANDS: dict[str, tuple[str, str]] = {
    "scenes": ("rfusion_jax.cli.scenes", "build a pile bank (drop-and-settle) with plots"),
    "train": ("rfusion_jax.cli.train", "train the DQN policy"),
    "eval": ("rfusion_jax.cli.eval", "run the paper's experiments, write a report"),
    "run": (
        "rfusion_jax.cli.run",
        "run an exported policy on the MuJoCo digital twin, or a real UR5e with --robot "
        "(NumPy runtime, no JAX)",
    ),
    "replay": (
        "rfusion_jax.cli.replay",
        "re-run a run's log.mcap offline and check it takes the same decisions (no JAX)",
    ),
    "sweep": ("rfusion_jax.cli.sweep", "run a config sweep (vmapped variants, jobs, Ray)"),
    "bench": ("rfusion_jax.cli.bench", "benchmarks (write bench/results/NAME-DEVICE.json)"),
    "config": (
        "rfusion_jax.cli.config",
        "print the resolved config (YAML), or every key with --keys",
    ),
}


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="YAML config file (none: the built-in defaults)")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="KEY=VALUE",
        help="dotted overrides, e.g. world.n_objects=20",
    )


_EPILOG = (
    "Every command takes --config FILE (YAML; `base:` names a file it extends) and dotted "
    "overrides KEY=VALUE anywhere on the line, e.g. `rfusion train world.n_objects=20 "
    "train.lr=3e-4`. `rfusion config --keys` lists every key with its value, range and help."
)


class _Help(argparse.HelpFormatter):
    """Help that states each option's default, where it has one worth stating."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        quiet = (None, False, argparse.SUPPRESS)
        if (
            action.option_strings
            and action.default != ""
            and not any(action.default is v for v in quiet)
        ):
            h += " (default: %(default)s)"
        return h


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line; ``only``: import and add the arguments of that command alone (the
    others are listed with their help), ``None``: of every command."""
    ap = argparse.ArgumentParser(
        prog="rfusion", description=__doc__.splitlines()[0], epilog=_EPILOG
    )
    sub = ap.add_subparsers(dest="command", required=True)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=_Help)
        if only is None or name == only:
            # the command's own arguments first: its positionals precede the KEY=VALUE list
            add = getattr(importlib.import_module(module), "add_args", None)
            if add is not None:
                add(p)
            _add_common(p)
    return ap


_OVERRIDE = re.compile(r"^[A-Za-z_]\w*(\.\w+)+=")


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line; dotted overrides (``section.key=value``) may stand anywhere,
    before or after the options (argparse alone takes them only right after the positionals)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    over = [t for t in argv if _OVERRIDE.match(t)]
    rest = [t for t in argv if not _OVERRIDE.match(t)]
    command = next((t for t in rest if not t.startswith("-")), "")
    args = build_parser(only=command).parse_args(rest)
    args.overrides = list(getattr(args, "overrides", None) or []) + over
    return args


def main(argv: list[str] | None = None) -> int:
    git_commit()  # pin the code version now: what this run's artifacts will name
    try:
        args = parse(argv)
    except UsageError as e:
        print(f"{e.prog}: {e}", file=sys.stderr)
        return 1
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        print(f"rfusion: config error: {e}", file=sys.stderr)
        return 2
    mod = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(mod.main(cfg, args) or 0)
    except ConfigError as e:
        print(f"rfusion: config error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:
        if type(e).__module__ == "builtins" and isinstance(e, ValueError) and not str(e):
            raise
        print(f"rfusion {args.command}: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        if e.filename is None:  # not a file's: a bug or the hardware, keep its traceback
            raise
        print(f"rfusion {args.command}: {e}", file=sys.stderr)  # names the file
        return 1
