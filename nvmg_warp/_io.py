"""Atomic file writing: write to a temporary file in the target folder, then rename.

A crash or an exception mid-write therefore never leaves a half-written file under the final name.
The temporary files are named ``.NAME.XXXXXXXX.tmp.SUFFIX``; SIGINT removes them as the
``KeyboardInterrupt`` unwinds, and after :func:`install_signal_cleanup` SIGTERM does the same.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

#: Exit status after SIGTERM (128 + 15, what a shell reports for a process killed by SIGTERM).
SIGTERM_EXIT_CODE = 143

_live_tmp: set[Path] = set()  # temporary files of the atomic writes in progress (all threads)
# re-entrant: the SIGTERM handler runs in the main thread, possibly while that thread holds the lock
_live_lock = threading.RLock()
_sigterm = threading.Event()  # set by the handler of install_signal_cleanup
_atexit_registered = False
_stderr_fd: int | None = None  # a duplicate of fd 2 taken at install time (see _say)


def sigterm_received() -> bool:
    """True once SIGTERM arrived under :func:`install_signal_cleanup` (the process is on its way out).

    The CLI's exception handlers use it to stay silent about an error that is only the consequence of
    the termination (library code that caught the :class:`Terminated` and raised something else).
    """
    return _sigterm.is_set()


def _exit_143_after_sigterm() -> None:
    # an atexit hook: whatever exit status the unwinding ended with (a library may have turned the
    # Terminated into another error and the CLI into exit 1), a terminated process exits 143
    if _sigterm.is_set():
        remove_temporary_files()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(SIGTERM_EXIT_CODE)


def _say(line: str) -> None:
    # through the fd 2 of install time: code that redirects fd 2 for a while (init_warp captures
    # Warp's native notices) must not swallow the termination line
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    data = (line.rstrip("\n") + "\n").encode(errors="replace")
    try:
        if _stderr_fd is None:
            raise OSError
        os.write(_stderr_fd, data)
    except OSError:
        with contextlib.suppress(Exception):  # stderr closed: still exit cleanly
            sys.stderr.write(data.decode())
            sys.stderr.flush()


class Terminated(SystemExit):
    """Raised in the main thread by SIGTERM once :func:`install_signal_cleanup` is active.

    A ``SystemExit`` subclass: uncaught, the interpreter exits with its code (143) and no traceback,
    after ``finally`` blocks (and ``with`` exits) ran as for ``KeyboardInterrupt``.
    """


def install_signal_cleanup(*, message: str = "nvmg-warp: terminated by SIGTERM; temporary files removed",
                           grace_s: float = 3.0) -> bool:
    """Make SIGTERM behave like SIGINT: remove atomic writes' temporary files, then exit 143.

    The handler (1) ignores further SIGTERMs, (2) deletes every temporary file of an
    :func:`atomic_path` in progress, in any thread, (3) writes ``message`` as one line to stderr,
    (4) starts a watchdog thread and (5) raises :class:`Terminated` (``SystemExit(143)``) in the main
    thread, so the stack unwinds through ``finally`` blocks and no final file is replaced by a partial
    one.  An ``atexit`` hook makes the exit status 143 however the unwinding ended.

    The watchdog ends the process with ``os._exit(143)`` (after removing the temporary files again)
    if it is still alive ``grace_s`` seconds later.  Two cases need it: Python runs signal handlers
    only between bytecodes of the main thread, so a long native call (one Warp launch, one torch op)
    delays the exception; and some libraries swallow it (trimesh wraps its optional imports in
    ``except BaseException``; a SIGTERM that lands in such an import was seen to let the run finish
    with exit 0).

    Call it from the CLI's ``main``; repeated calls are harmless.  Library code never installs it.

    Args:
        message: The stderr line.
        grace_s: Seconds the normal unwinding gets before the hard exit [s].

    Returns:
        True when installed; False (nothing changed) outside the main thread, where Python cannot
        set signal handlers (e.g. ``main([...])`` called from a worker thread).
    """
    global _atexit_registered, _stderr_fd
    if threading.current_thread() is not threading.main_thread():
        return False
    if _stderr_fd is None:
        with contextlib.suppress(OSError):
            _stderr_fd = os.dup(2)
    if not _atexit_registered:
        import atexit

        atexit.register(_exit_143_after_sigterm)
        _atexit_registered = True

    def _watchdog():
        time.sleep(grace_s)
        # still alive: the exception was swallowed or the main thread is stuck in native code
        remove_temporary_files()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(SIGTERM_EXIT_CODE)

    def _on_sigterm(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _sigterm.set()
        remove_temporary_files()
        _say(message)
        threading.Thread(target=_watchdog, name="nvmg-sigterm-watchdog", daemon=True).start()
        raise Terminated(SIGTERM_EXIT_CODE)

    signal.signal(signal.SIGTERM, _on_sigterm)
    return True


@contextlib.contextmanager
def track_temporary(path: str | os.PathLike) -> Iterator[Path]:
    """Register a temporary file (or folder) made by other means than :func:`atomic_path` for the SIGTERM cleanup.

    Inside the ``with`` block a SIGTERM (after :func:`install_signal_cleanup`) deletes ``path`` even if
    the unwinding never reaches the caller's own cleanup (see the watchdog).  The file itself is neither
    created nor removed by this context manager.
    """
    p = Path(path)
    with _live_lock:
        _live_tmp.add(p)
    try:
        yield p
    finally:
        with _live_lock:
            _live_tmp.discard(p)


def remove_temporary_files() -> list[Path]:
    """Delete the temporary files (and staging folders) of all writes in progress; returns those removed."""
    with _live_lock:
        paths = list(_live_tmp)
    removed = []
    for p in paths:
        if p.is_dir():  # a staging folder of an output set (nvmg_warp.export.bundle)
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            removed.append(p)
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    Args:
        path: Final destination.
        suffix: Suffix of the temporary file (defaults to that of ``path``, so writers that infer
            the format from the extension keep working).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
    tmp_path = Path(tmp)
    try:
        os.close(fd)
        with _live_lock:
            _live_tmp.add(tmp_path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    try:
        yield tmp_path
        # mkstemp creates 0600; give the file the mode a plain open() would (0666 minus umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    finally:
        with _live_lock:
            _live_tmp.discard(tmp_path)
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], None], *, suffix: str | None = None) -> Path:
    """Call ``writer(tmp_path)`` then move the result onto ``path``. Returns ``Path(path)``."""
    with atomic_path(path, suffix=suffix) as tmp:
        writer(tmp)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_atomic(path, lambda p: p.write_text(text, encoding="utf-8"))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return write_atomic(path, lambda p: p.write_bytes(data))
