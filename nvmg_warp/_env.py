"""Integer settings from the environment (``NVMG_*``), read and validated in one place."""

from __future__ import annotations

import os

from .errors import ConfigError


def env_int(name: str, *, minimum: int, meaning: str = "") -> int | None:
    """``int($name)``, or ``None`` when it is unset or empty.

    Raises:
        ConfigError: Not an integer, or below ``minimum`` (``meaning`` says what ``minimum`` stands for).
    """
    raw = os.environ.get(name, "").strip()
    if not raw:
        return None
    try:
        value = int(raw)
    except ValueError:
        raise ConfigError(f"{name}={raw!r} is not an integer (>= {minimum}{meaning})") from None
    if value < minimum:
        raise ConfigError(f"{name}={raw!r} must be >= {minimum}{meaning}")
    return value
