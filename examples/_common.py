"""Shared helpers of the soft-body examples: argparse flags, image strips, simulation checks."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco is imported anywhere


def make_parser(description: str, *, iters: int, target_tets: int | None = None) -> argparse.ArgumentParser:
    """The flags every example takes: --device --headless --iters --output-dir --test (and --target-tets)."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--device", default=None, help="Warp device for meshing (cpu, cuda:0)")
    p.add_argument("--headless", action="store_true", help="no viewer window; write images only")
    p.add_argument("--iters", type=int, default=iters, help=f"frames to simulate (default {iters})")
    p.add_argument("--output-dir", default="example_output", help="where images and meshes go")
    p.add_argument("--test", action="store_true", help="run test_final() at the end (exit 1 on failure)")
    if target_tets is not None:
        p.add_argument("--target-tets", type=int, default=target_tets,
                       help=f"tet budget of the soft body (default {target_tets}; CI runs fewer)")
    return p


def generate_sim_body(source, **kwargs):
    """:func:`nvmg_warp.pipeline.generate_sim_body` (one import for every example)."""
    from nvmg_warp.pipeline import generate_sim_body as gen

    return gen(source, **kwargs)


def flex_elements(model, flex_id: int) -> np.ndarray:
    """Global flex-vertex indices of the tets of flex ``flex_id``, (T, 4) int64."""
    adr = int(model.flex_elemdataadr[flex_id])
    n = int(model.flex_elemnum[flex_id])
    return model.flex_elem[adr: adr + 4 * n].reshape(n, 4).astype(np.int64) + int(model.flex_vertadr[flex_id])


def tet_volumes(x: np.ndarray, elems: np.ndarray) -> np.ndarray:
    """Signed volumes of tets ``elems`` at positions ``x``, (T,)."""
    a = x[elems[:, 0]]
    return np.einsum("ij,ij->i", x[elems[:, 1]] - a, np.cross(x[elems[:, 2]] - a, x[elems[:, 3]] - a)) / 6.0


class StripRecorder:
    """Collects frames with MuJoCo's renderer (osmesa/egl) or, without OpenGL, a matplotlib scatter."""

    def __init__(self, model, *, width: int = 320, height: int = 240, camera: str | int = -1):
        self.model = model
        self.frames: list[np.ndarray] = []
        self.camera = camera
        self.renderer = None
        self.backend = "matplotlib"
        os.environ.setdefault("MUJOCO_GL", "osmesa")
        try:
            import mujoco

            self.renderer = mujoco.Renderer(model, height, width)
            self.backend = f"mujoco ({os.environ.get('MUJOCO_GL')})"
        except Exception:  # noqa: BLE001 - any OpenGL failure -> fallback
            self.renderer = None
        self.size = (width, height)

    def capture(self, data) -> None:
        """Render the current state into the strip."""
        if self.renderer is not None:
            self.renderer.update_scene(data, camera=self.camera)
            self.frames.append(self.renderer.render().copy())
            return
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(self.size[0] / 80, self.size[1] / 80), dpi=80)
        ax = fig.add_subplot(projection="3d")
        x = data.flexvert_xpos
        ax.scatter(x[:, 0], x[:, 1], x[:, 2], s=2, c=x[:, 2], cmap="viridis")
        span = max(float(np.ptp(x, axis=0).max()), 0.05)
        c = x.mean(0)
        ax.set_xlim(c[0] - span, c[0] + span)
        ax.set_ylim(c[1] - span, c[1] + span)
        ax.set_zlim(0, 2 * span)
        ax.set_axis_off()
        fig.canvas.draw()
        self.frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)

    def save(self, path: str | os.PathLike, *, count: int = 6) -> Path:
        """Write ``count`` evenly spaced frames side by side as one PNG."""
        from PIL import Image

        if not self.frames:
            raise RuntimeError("no frames captured")
        idx = np.unique(np.linspace(0, len(self.frames) - 1, min(count, len(self.frames))).round().astype(int))
        strip = np.concatenate([self.frames[i] for i in idx], axis=1)
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(strip).save(path)
        return path

    def close(self) -> None:
        """Free the OpenGL context (avoids an error at interpreter exit)."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


class FlexVolumeWatch:
    """Smallest tet volume ratio (current / rest) seen so far, over every flex of a model."""

    def __init__(self, model, data):
        self.elems = [flex_elements(model, i) for i in range(model.nflex)]
        self.vol0 = [tet_volumes(data.flexvert_xpos, e) for e in self.elems]
        self.min_ratio = 1.0

    def update(self, data) -> float:
        """Fold the current state in; returns the running minimum (< 0: a tet inverted)."""
        for e, v0 in zip(self.elems, self.vol0):
            self.min_ratio = min(self.min_ratio, float((tet_volumes(data.flexvert_xpos, e) / v0).min()))
        return self.min_ratio
