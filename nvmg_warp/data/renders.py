"""Training renders of the procedural shapes: MuJoCo's offscreen OpenGL renderer, headless (EGL/OSMesa).

Each shape (``generate_shape(category, seed)``, unit cube, y up) becomes a static mesh geom of a MuJoCo
model (z up: ``(x, y, z) -> (x, -z, y)``) and is photographed from random viewpoints under random
lighting, on a white background (ShapeNet-render style). The ranges, per view:

================  =============================================================================
camera azimuth    uniform [0, 360) deg about the vertical axis through the shape's centre
camera elevation  uniform [ELEVATION_DEG] = [10, 40] deg above the horizon
camera distance   uniform [DISTANCE] = [2.0, 2.6] x the unit cube's side, vertical field of view 30 deg
look-at jitter    uniform +-0.03 per axis around the bounding-box centre
key light         directional, azimuth uniform [0, 360), elevation uniform [30, 80] deg,
                  diffuse intensity uniform [0.5, 0.9]; a head light of 0.1-0.3 fills the shadows
ambient           uniform [0.15, 0.35] (grey)
shape colour      RGB each uniform [0.35, 0.9] (one colour per view), specular 0.1-0.5
================  =============================================================================

The OpenGL back end is ``MUJOCO_GL`` if set; otherwise EGL when ``libEGL`` is present, else OSMesa (CI
installs ``libosmesa6``). It must be chosen before MuJoCo is first imported, which this module does at
import time. Everything here runs on a CPU machine (Mesa's llvmpipe) or a GPU one.
"""

from __future__ import annotations

import ctypes.util
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nvmg_warp.errors import NvmgError

if "MUJOCO_GL" not in os.environ:
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "osmesa"

#: Ranges of the random views (see the module docstring).
AZIMUTH_DEG = (0.0, 360.0)
ELEVATION_DEG = (10.0, 40.0)
DISTANCE = (2.0, 2.6)
FOVY_DEG = 30.0
LOOKAT_JITTER = 0.03
LIGHT_ELEVATION_DEG = (30.0, 80.0)
LIGHT_DIFFUSE = (0.5, 0.9)
HEADLIGHT = (0.1, 0.3)
AMBIENT = (0.15, 0.35)
COLOR = (0.35, 0.9)
SPECULAR = (0.1, 0.5)
#: Image side of the training renders [px].
IMAGE_SIZE = 96


class RenderError(NvmgError):
    """The offscreen renderer could not be created or produced no picture."""


@dataclass
class View:
    """One random view: camera and lighting (angles in degrees, lengths in unit-cube sides)."""

    azimuth: float
    elevation: float
    distance: float
    lookat: tuple[float, float, float]
    light_azimuth: float
    light_elevation: float
    light_diffuse: float
    headlight: float
    ambient: float
    color: tuple[float, float, float]
    specular: float

    def as_array(self) -> np.ndarray:
        """The 15 numbers of the view, float32 (order of the fields)."""
        return np.array([self.azimuth, self.elevation, self.distance, *self.lookat, self.light_azimuth,
                         self.light_elevation, self.light_diffuse, self.headlight, self.ambient, *self.color,
                         self.specular], np.float32)


def random_view(rng: np.random.Generator) -> View:
    """Draw a view within the documented ranges."""
    u = rng.uniform
    return View(azimuth=u(*AZIMUTH_DEG), elevation=u(*ELEVATION_DEG), distance=u(*DISTANCE),
                lookat=tuple(u(-LOOKAT_JITTER, LOOKAT_JITTER, 3)), light_azimuth=u(0.0, 360.0),
                light_elevation=u(*LIGHT_ELEVATION_DEG), light_diffuse=u(*LIGHT_DIFFUSE),
                headlight=u(*HEADLIGHT), ambient=u(*AMBIENT), color=tuple(u(*COLOR, 3)), specular=u(*SPECULAR))


def _model_xml(size: int) -> str:
    # one placeholder mesh; the shape's vertices and faces go in through MjSpec
    return f"""<mujoco>
  <visual><global offwidth="{size}" offheight="{size}" fovy="{FOVY_DEG}"/>
    <headlight active="1"/><quality shadowsize="0"/></visual>
  <asset><texture name="sky" type="skybox" builtin="flat" rgb1="1 1 1" rgb2="1 1 1" width="8" height="8"/>
  </asset>
  <worldbody><light name="key" directional="true" castshadow="false" pos="0 0 3" dir="0 0 -1"/></worldbody>
</mujoco>"""


class ShapeRenderer:
    """Offscreen renderer of triangle meshes (y up, unit cube) from any :class:`View`.

    Several meshes may share one model (and one OpenGL context, whose creation costs far more than a
    picture); :meth:`render` shows one of them at a time.

    Args:
        meshes: ``[(vertices (V, 3) float y up, faces (F, 3) int), ...]``, or one such pair.
        size: Image side [px].

    Raises:
        RenderError: MuJoCo cannot compile a mesh or open an OpenGL context.
    """

    def __init__(self, meshes, *, size: int = IMAGE_SIZE):
        import mujoco

        if isinstance(meshes, tuple) and len(meshes) == 2 and np.asarray(meshes[0]).ndim == 2:
            meshes = [meshes]
        spec = mujoco.MjSpec.from_string(_model_xml(size))
        self.centers = []
        for i, (vertices, faces) in enumerate(meshes):
            v = np.asarray(vertices, np.float64)
            zup = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
            self.centers.append(0.5 * (zup.min(0) + zup.max(0)))
            spec.add_mesh(name=f"shape{i}", uservert=zup.ravel().tolist(),
                          userface=np.asarray(faces, np.int64).ravel().tolist())
            geom = spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"shape{i}", name=f"shape{i}")
            geom.contype = geom.conaffinity = 0
        try:
            self.model = spec.compile()
        except Exception as exc:  # mujoco raises ValueError or its own error types
            raise RenderError(f"MuJoCo could not compile the shape mesh: {exc}") from exc
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        try:
            self.renderer = mujoco.Renderer(self.model, size, size)
        except Exception as exc:
            raise RenderError(f"no offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}") from exc
        self.size = size
        self.count = len(self.centers)
        self._mujoco = mujoco

    def render(self, view: View, index: int = 0) -> np.ndarray:
        """Picture of mesh ``index`` from ``view``, shape (size, size, 3), uint8, white background."""
        mj = self._mujoco
        m = self.model
        if not 0 <= index < self.count:
            raise RenderError(f"mesh index {index} outside 0..{self.count - 1}")
        m.geom_rgba[:, 3] = 0.0  # geoms of alpha 0 are not drawn
        m.geom_rgba[index] = (*view.color, 1.0)
        m.mat_specular[:] = view.specular
        m.vis.headlight.diffuse[:] = view.headlight
        m.vis.headlight.ambient[:] = view.ambient
        la, le = np.radians(view.light_azimuth), np.radians(view.light_elevation)
        m.light_dir[0] = -np.array([np.cos(le) * np.cos(la), np.cos(le) * np.sin(la), np.sin(le)])
        m.light_diffuse[0] = view.light_diffuse
        m.light_ambient[0] = 0.0
        cam = mj.MjvCamera()
        cam.type = mj.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.centers[index] + np.asarray(view.lookat)
        cam.distance = view.distance
        cam.azimuth = view.azimuth
        cam.elevation = -view.elevation  # MuJoCo: negative elevation looks down
        self.renderer.update_scene(self.data, camera=cam)
        return np.ascontiguousarray(self.renderer.render())

    def close(self) -> None:
        """Free the OpenGL context."""
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _view_rng(category: str, seed: int, view_seed: int) -> np.random.Generator:
    from .procedural import CATEGORY_IDS

    return np.random.default_rng(np.random.SeedSequence([int(seed), CATEGORY_IDS[category], 7919, int(view_seed)]))


def render_shapes(items, views: int, *, size: int = IMAGE_SIZE, view_seed: int = 0,
                  meshes=None) -> tuple[np.ndarray, np.ndarray]:
    """Render ``views`` random views of each ``generate_shape(category, seed)`` in ``items``.

    The views of a shape depend only on ``(category, seed, view_seed)``, not on the batch.

    Args:
        items: ``[(category, seed), ...]`` (one OpenGL context for all of them).
        views: Views per shape.
        size: Image side [px].
        view_seed: Seed of the view draws (another value gives other views of the same shapes).
        meshes: The shapes' meshes if already generated (``trimesh.Trimesh`` each), else None.

    Returns:
        ``(images (len(items)*views, size, size, 3) uint8, view parameters (len(items)*views, 15)
        float32)``, shape-major.
    """
    from .procedural import generate_shape

    if meshes is None:
        meshes = [generate_shape(c, s) for c, s in items]
    imgs, params = [], []
    with ShapeRenderer([(m.vertices, m.faces) for m in meshes], size=size) as r:
        for i, (c, s) in enumerate(items):
            rng = _view_rng(c, s, view_seed)
            for _ in range(views):
                v = random_view(rng)
                imgs.append(r.render(v, i))
                params.append(v.as_array())
    return np.stack(imgs), np.stack(params)


def render_shape(category: str, seed: int, views: int, *, size: int = IMAGE_SIZE,
                 view_seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_shapes` of one shape: ``(images (views, size, size, 3) uint8, views (views, 15))``."""
    return render_shapes([(category, seed)], views, size=size, view_seed=view_seed)


def _job(args: tuple) -> tuple:
    items, views, size, resolution = args
    from .procedural import generate_shape
    from .voxels import parity_voxelize

    meshes = [generate_shape(c, s) for c, s in items]
    imgs, params = render_shapes(items, views, size=size, meshes=meshes)
    packed = []
    for mesh in meshes:
        occ, _, _ = parity_voxelize(mesh.vertices, mesh.faces, resolution, padding=1, band=0.5)
        packed.append(np.packbits(occ.ravel()))
    return imgs, params, np.stack(packed)


def build_render_dataset(path: str | os.PathLike, categories, seeds, *, views: int = 4, size: int = IMAGE_SIZE,
                         resolution: int = 32, workers: int = 1, callback=None) -> Path:
    """Render ``views`` views of every ``(category, seed)`` and store them beside the shapes' voxel grids.

    The grids are voxelized exactly like the diffusion training data (``generate_voxel_dataset``), so
    seeds 0..1199 of a class give the grids of ``.train/train.npz``.

    Args:
        path: Output ``.npz`` (compressed), written atomically. Keys: ``images`` (N*views, size, size, 3)
            uint8; ``shape_index`` (N*views,) int64 into the shape arrays; ``views`` (N*views, 15) float32;
            ``packed`` (N, r^3/8) uint8 bit-packed grids (y up, [x, y, z]); ``labels`` (N,) int64;
            ``seeds`` (N,) int64; ``classes``; ``resolution``.
        categories: Class names (label = index in this list).
        seeds: Shape seeds, the same for every class.
        views: Views per shape.
        size: Image side [px].
        resolution: Grid side.
        workers: Processes (each opens its own OpenGL context).
        callback: Called as ``callback(done, total)``.
    """
    from nvmg_warp._io import write_atomic

    items = [(c, int(s)) for c in categories for s in seeds]
    labels = np.array([categories.index(c) for c, _ in items], np.int64)
    per_job = 25  # shapes per OpenGL context
    jobs = [(items[i:i + per_job], int(views), int(size), int(resolution)) for i in range(0, len(items), per_job)]
    results = []
    done = 0
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for r in pool.imap(_job, jobs):
                results.append(r)
                done += len(r[2])
                if callback:
                    callback(done, len(items))
    else:
        for j in jobs:
            results.append(_job(j))
            done += len(results[-1][2])
            if callback:
                callback(done, len(items))
    arrays = {
        "images": np.concatenate([r[0] for r in results]),
        "views": np.concatenate([r[1] for r in results]),
        "shape_index": np.repeat(np.arange(len(items)), views),
        "packed": np.concatenate([r[2] for r in results]),
        "labels": labels,
        "seeds": np.array([s for _, s in items], np.int64),
        "classes": np.array(list(categories)),
        "resolution": np.array(resolution),
    }
    return write_atomic(path, lambda p: np.savez_compressed(p, **arrays))


def load_render_dataset(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a :func:`build_render_dataset` file; ``occupancy`` (N, r, r, r) bool is unpacked."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    r = int(d["resolution"])
    d["occupancy"] = np.unpackbits(d["packed"], axis=1, count=r ** 3).reshape(-1, r, r, r).astype(bool)
    d["classes"] = [str(c) for c in d["classes"]]
    return d
