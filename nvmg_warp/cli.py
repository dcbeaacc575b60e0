"""Command-line entry point ``nvmg-warp``: argparse subcommands, one module ``cli_<cmd>`` each.

Each subcommand module exposes ``add_args(parser)`` and ``run(args) -> int``. This is the only place
(with the ``cli_*`` modules) that prints. An :class:`~nvmg_warp.errors.NvmgError` becomes one line on
stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import NvmgError

#: subcommand name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "mesh": ("nvmg_warp.cli_mesh", "mesh a surface (OBJ/STL/PLY/OFF/GLB) or voxel grid into a tet mesh"),
    "quality": ("nvmg_warp.cli_quality", "print the quality report of a tet mesh file"),
    "data": ("nvmg_warp.cli_data", "make shape data: procedural shapes, voxel datasets"),
    "train": ("nvmg_warp.cli_train", "train a network (diffusion)"),
    "generate": ("nvmg_warp.cli_generate", "generate voxel shapes with the diffusion model"),
    "eval": ("nvmg_warp.cli_eval", "evaluate generation metrics and mesh quality"),
}


def add_common_args(parser: argparse.ArgumentParser) -> None:
    """Flags every subcommand shares: ``--device``, ``--seed``, ``--quiet``."""
    parser.add_argument("--device", default=None, help="compute device: cpu, cuda, cuda:0 (default: cpu)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or chatter")


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser (imports every subcommand module)."""
    parser = argparse.ArgumentParser(prog="nvmg-warp", description=__doc__.splitlines()[0])
    from . import __version__

    parser.add_argument("--version", action="version", version=f"nvmg-warp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (modname, help_) in SUBCOMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name != modname:
                raise
            continue
        p = sub.add_parser(name, help=help_, description=help_)
        mod.add_args(p)
        p.set_defaults(_run=mod.run)
    return parser


def _quiet_warp() -> None:
    # Warp prints its banner and per-module load lines on stdout, which would corrupt --json output.
    try:
        import warp
    except ImportError:  # pragma: no cover - warp is a core dependency
        return
    warp.config.quiet = True  # Warp < 1.10
    if hasattr(warp.config, "log_level"):
        warp.config.log_level = 30  # warnings and errors only (they go to stderr)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (0 ok, 1 failure, 2 bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _quiet_warp()
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 1
    try:
        return int(args._run(args) or 0)
    except NvmgError as exc:
        print(f"nvmg-warp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
