"""Command-line entry point ``nvmg-warp``: argparse -> options -> library -> print.

One module per subcommand (``nvmg_warp.cli.<cmd>``), each exposing ``add_args(parser)`` and
``run(args) -> int``. This package is the only place that prints. The error contract is kept here,
once: an :class:`~nvmg_warp.errors.NvmgError` (bad input, a value out of range, an unwritable output)
is one line on stderr and exit code 2; an ``OSError`` is one line and exit 2 as well; any other
exception is a bug, reported in one line with exit 1 (``NVMG_DEBUG=1`` shows the traceback);
Ctrl-C and SIGTERM clean up their temporary files and exit 130 / 143.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from nvmg_warp.errors import NvmgError

#: subcommand name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "mesh": ("nvmg_warp.cli.mesh", "mesh a surface (OBJ/STL/PLY/OFF/GLB) or voxel grid into a tet mesh"),
    "quality": ("nvmg_warp.cli.quality", "print the quality report of a tet mesh file"),
    "scene": ("nvmg_warp.cli.scene", "compose soft bodies and rigid objects into one MuJoCo scene"),
    "voxels": ("nvmg_warp.cli.voxels", "edit voxel shapes: convert, add, remove and mix parts"),
    "data": ("nvmg_warp.cli.data", "make shape data: procedural shapes, voxel datasets"),
    "train": ("nvmg_warp.cli.train", "train a network (diffusion)"),
    "generate": ("nvmg_warp.cli.generate", "generate voxel shapes with the diffusion model"),
    "eval": ("nvmg_warp.cli.eval", "evaluate generation metrics and mesh quality"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors kept to the contract: one line on stderr, exit 2."""

    def error(self, message: str):  # noqa: D102
        self.exit(2, f"{self.prog}: error: {message}\n")


def int_in(lo: int, hi: int | None = None):
    """Argparse ``type=``: an integer in ``[lo, hi]`` (a bad value is a usage error: one line, exit 2)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi if hi is not None else 'inf'}], got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def add_common_args(parser: argparse.ArgumentParser, *, seed_default: int | None = 0) -> None:
    """Flags every subcommand shares: ``--device``, ``--seed``, ``--quiet``."""
    from nvmg_warp.options import MAX_SEED

    parser.add_argument("--device", default=None, help="compute device: cpu, cuda, cuda:0 (default: cpu)")
    parser.add_argument("--seed", type=int_in(0, MAX_SEED), default=seed_default,
                        help="random seed, 0 .. 2^32-1 (default: 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or chatter")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; only ``command``'s module is imported (none for the top-level help).

    Importing one subcommand module, not eight, keeps the start-up of a ``mesh`` run short.
    """
    from nvmg_warp import __version__

    parser = _Parser(prog="nvmg-warp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"nvmg-warp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (modname, help_) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == command:
            mod = importlib.import_module(modname)
            mod.add_args(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code (0 ok, 1 failure, 2 bad input)."""
    # numpy's BLAS worker threads spin on the second core and buy nothing for this workload's small
    # matrices (measured: 0.34 s of CPU per run outside the main thread); set before numpy loads
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    # torch's OpenMP threads spin while they wait: on a loaded machine two of them burnt 2-3x the CPU of
    # one (sampling 11-14 CPU-s a shape instead of 5); passive waits keep it at one thread's (set before
    # torch loads)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import warnings

    from nvmg_warp._io import install_signal_cleanup, sigterm_received
    from nvmg_warp._warp import init_warp
    from nvmg_warp.errors import PartsDroppedWarning

    warnings.simplefilter("ignore", PartsDroppedWarning)  # the commands print their own line for it

    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in SUBCOMMANDS else None)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 1
    install_signal_cleanup()
    if not getattr(args, "_warp_later", False):
        init_warp()  # quiet, before anything can touch Warp; `generate` does it on its prefetch thread
    prog = f"nvmg-warp {args.command}"
    try:
        return int(args._run(args) or 0)
    except NvmgError as exc:
        if sigterm_received():  # only the consequence of the termination: its line is already out
            return 143
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f" {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"{prog}: error:{where} {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the contract: no traceback for any input
        if sigterm_received():
            return 143
        if os.environ.get("NVMG_DEBUG"):
            raise
        print(f"{prog}: internal error: {type(exc).__name__}: {exc} (NVMG_DEBUG=1 shows the traceback)",
              file=sys.stderr)
        return 1


# True once console_main runs: the process is the ``nvmg-warp`` command, whose entry module is safe to
# re-import in spawned workers (generate's writer processes); a user's script calling main() may not be.
RUNNING_AS_COMMAND = False


def console_main() -> None:
    """The ``nvmg-warp`` executable: :func:`main`, then a process exit that skips the interpreter's teardown.

    Every output is committed (atomic renames) and every worker joined before :func:`main` returns, so
    what is left of a normal exit is freeing torch's and Warp's module state: measured 0.4 s for an
    ``import torch`` alone and about 0.9 s after a ``generate --for-sim`` run (2 cores), against 0.05 s
    here. ``NVMG_FAST_EXIT=0`` keeps the normal exit (atexit hooks, module teardown).
    """
    global RUNNING_AS_COMMAND
    RUNNING_AS_COMMAND = True
    rc = main()
    if os.environ.get("NVMG_FAST_EXIT", "1") == "0":
        sys.exit(rc)
    from nvmg_warp._io import SIGTERM_EXIT_CODE, remove_temporary_files, sigterm_received

    if sigterm_received():
        rc = SIGTERM_EXIT_CODE  # what the atexit hook of install_signal_cleanup would have made it
    remove_temporary_files()  # none is left after a normal return; cheap, and safe if one is
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``| head``): nothing more can be said
            pass
    os._exit(rc)


if __name__ == "__main__":  # pragma: no cover
    console_main()
