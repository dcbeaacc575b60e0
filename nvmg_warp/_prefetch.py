"""Module imports on a background thread, while the main thread computes (one helper for every command).

A Warp CPU launch and torch's convolutions release the GIL, so on two cores the import of the modules a
command needs later (meshio, MuJoCo, the deformation kernels: 1-2 s of CPU) runs beside the
work that comes before them. ``NVMG_PREFETCH=0`` turns it off.
"""

from __future__ import annotations

import importlib
import os
import sys
import threading
from collections.abc import Iterable

__all__ = ["prefetch_imports"]


def _import(name: str) -> None:
    if name.startswith("matplotlib") or name.startswith("mpl_toolkits"):
        import matplotlib

        matplotlib.use("Agg", force=False)  # as nvmg_warp.export.preview sets it: no display needed
    importlib.import_module(name)
    if name == "warp":
        from ._warp import init_warp

        init_warp()  # quiet; loads Warp's native library (about 1 s of CPU)


def prefetch_imports(names: Iterable[str], *, before: Iterable[str] = (),
                     name: str = "nvmg-prefetch", kernels: Iterable[str] = (),
                     kernel_device: str | None = "cpu") -> threading.Thread | None:
    """Import ``names`` in order in a started daemon thread; ``join()`` it before relying on them.

    Args:
        names: Module names (``"warp"`` is also initialised, ``matplotlib*`` gets the Agg backend).
            Those already imported are skipped.
        before: Modules imported here, in the calling thread, first: what the caller imports next, so the
            two threads never wait on each other's module locks in opposite orders.
        name: The thread's name.
        kernels: Warp kernel modules (``"nvmg_warp.kernels.barrier"``, ...) to load on the CPU device before
            the imports: on a cold kernel cache (a fresh install) they compile there, beside the caller's
            work, instead of at their first launch; on a warm one this reads the cached binaries early.
        kernel_device: The caller's Warp device: the kernels are loaded only when it is the CPU (``None``:
            Warp's preferred device, known once Warp is initialised in the thread).

    Returns:
        The thread, or ``None`` when nothing is left to do or ``NVMG_PREFETCH=0``. An import or load that
        fails in the thread is skipped: the caller's own import or launch raises it where it matters.
    """
    todo = [n for n in names if n not in sys.modules]
    kernels = list(kernels)
    if (not todo and not kernels) or os.environ.get("NVMG_PREFETCH", "1") == "0":
        return None
    for n in before:
        importlib.import_module(n)

    def work():
        if kernels:  # first: Warp and its kernel modules import nothing the caller is importing meanwhile (torch)
            try:
                from ._warp import init_warp

                wp = init_warp()
                # no device named: the caller's launches go to Warp's preferred device; load for it only if
                # that is the CPU (a CUDA context is not made on a side thread); one module at a time (two
                # compiling threads were slower beside the sampling on 2 cores)
                if str(kernel_device or wp.get_preferred_device()).startswith("cpu"):
                    for k in kernels:
                        wp.load_module(importlib.import_module(k), device="cpu", max_workers=0)
            except Exception:  # noqa: BLE001, S110 - the first launch in the main thread reports it
                pass
        for n in todo:
            try:
                _import(n)
            except Exception:  # noqa: BLE001, S112 - the import in the main thread reports it
                continue

    thread = threading.Thread(target=work, name=name, daemon=True)
    thread.start()
    return thread
