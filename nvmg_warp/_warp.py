"""Warp start-up in one place: silence the banner and module-load lines, and validate device names.

Warp prints its initialisation banner ("Warp 1.x initialized: ...") and one "Module ... load on
device ... took ..." line per kernel module to *stdout* at its default log level (``LOG_INFO``).  A
library must not write to stdout, so every nvmg-warp module that initialises Warp goes through
:func:`init_warp`, which raises the threshold to ``LOG_WARNING`` first (sets ``wp.config.quiet`` on
older Warp versions); warnings and errors still reach stderr.
"""

from __future__ import annotations

import re

from .errors import ConfigError

_DEVICE_RE = re.compile(r"^(cpu|cuda)(?::(\d+))?$")


def init_warp(*, quiet: bool = True):
    """Import and initialise Warp; with ``quiet`` nothing of Warp's reaches stdout.

    Idempotent and cheap after the first call.  ``quiet=False`` leaves Warp's log level as it is
    (the caller wants the banner, e.g. a ``--verbose`` CLI).

    Returns:
        The ``warp`` module.
    """
    import warp as wp

    if quiet:
        # set before wp.init(): the banner is printed from inside it
        if hasattr(wp.config, "log_level"):  # recent Warp (1.20 here): a log-level threshold
            wp.config.log_level = max(wp.config.log_level, getattr(wp, "LOG_WARNING", 30))
        if hasattr(wp.config, "quiet"):  # older Warp (the project allows >= 1.5; 1.9 has it): a flag
            wp.config.quiet = True
    if quiet and not _INITIALISED:
        _init_without_driver_notice(wp)
    else:
        wp.init()
    return wp


_INITIALISED = False
#: What Warp's native library prints on a machine without a CUDA driver (from C, on fd 2, whatever the
#: log level): not a problem on a CPU machine, and it would break the CLI's one-line error contract.
_DRIVER_NOTICE = b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


def _init_without_driver_notice(wp) -> None:
    """``wp.init()`` with fd 2 captured; everything but the no-driver notice is passed on to stderr."""
    import contextlib
    import os
    import sys
    import tempfile

    global _INITIALISED
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real fd 2 (embedded interpreters): leave stderr alone
        wp.init()
        _INITIALISED = True
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            wp.init()
            _INITIALISED = True
        finally:
            # also when wp.init() raised (a SIGTERM's Terminated among others): whatever was written
            # meanwhile, e.g. the SIGTERM handler's stderr line, must still reach stderr
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read()
            rest = b"".join(line for line in text.splitlines(keepends=True) if not line.startswith(_DRIVER_NOTICE))
            if rest:
                sys.stderr.write(rest.decode(errors="replace"))
                sys.stderr.flush()


def check_device_name(name: str, cuda_device_count: int) -> str:
    """Validate a device name against a CUDA device count, without touching Warp.

    Args:
        name: ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (case and surrounding blanks ignored).
        cuda_device_count: CUDA devices present (0 without a driver/GPU).

    Returns:
        The canonical Warp device name (``"cpu"`` or ``"cuda:N"``; bare ``"cuda"`` is ``"cuda:0"``).

    Raises:
        ConfigError: Not a device name, or a CUDA device that is not there.
    """
    if not isinstance(name, str):
        raise ConfigError(f"device must be a string such as 'cpu' or 'cuda:0', got {name!r}")
    m = _DEVICE_RE.match(name.strip().lower())
    if m is None:
        raise ConfigError(f"device {name!r} is not a device name (expected 'cpu', 'cuda' or 'cuda:N')")
    if m.group(1) == "cpu":
        if m.group(2) is not None:
            raise ConfigError(f"device {name!r}: the CPU device takes no index (use 'cpu')")
        return "cpu"
    index = int(m.group(2) or 0)
    if cuda_device_count == 0:
        raise ConfigError(f"{name} requested but no CUDA device is available; use --device cpu")
    if index >= cuda_device_count:
        have = ", ".join(f"cuda:{i}" for i in range(cuda_device_count))
        raise ConfigError(f"{name} requested but only {cuda_device_count} CUDA device(s) exist ({have}); "
                          f"use one of them or --device cpu")
    return f"cuda:{index}"


def resolve_device(name: str | None) -> str:
    """A valid Warp device name for ``name``, or :class:`ConfigError`.

    Args:
        name: ``None`` (Warp's default: ``cuda:0`` when a GPU is present, else ``cpu``), ``"cpu"``,
            ``"cuda"`` or ``"cuda:N"``.

    Returns:
        ``"cpu"`` or ``"cuda:N"``.

    Raises:
        ConfigError: e.g. ``'bogus'``, ``'cuda:0'`` on a machine without a GPU
            ("cuda:0 requested but no CUDA device is available; use --device cpu"), ``'cuda:7'`` with one GPU.
    """
    wp = init_warp()
    count = int(wp.get_cuda_device_count()) if wp.is_cuda_available() else 0
    if name is None:
        return str(wp.get_device().alias)
    return check_device_name(name, count)
