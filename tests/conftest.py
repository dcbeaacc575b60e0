import os
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"

# MuJoCo picks its GL backend when first imported; unset, it takes glfw, which aborts the whole test
# process on a machine without a display. CI sets osmesa (.ci/run); elsewhere EGL (headless Mesa).
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def single_thread_torch():
    """One torch thread: on a loaded shared machine OpenMP spin-waiting makes tiny ops 100x slower."""
    torch = pytest.importorskip("torch")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session", autouse=True)
def _quiet_warp():
    try:
        import warp as wp
    except ImportError:
        return
    wp.config.quiet = True
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = 30


@pytest.fixture
def data_dir() -> Path:
    return DATA


def box_grid(shape=(8, 8, 8), lo=(2, 2, 2), hi=(5, 6, 4)) -> np.ndarray:
    occ = np.zeros(shape, dtype=bool)
    occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    return occ
