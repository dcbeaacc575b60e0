"""One options object from the command line (or TOML, or Python) to the pipeline, whole.

:class:`MeshOptions` holds every setting of a meshing job: the template (resolution or tet budget),
the deformation (:class:`~nvmg_warp.config.DeformConfig`), the closest-point source, units and
placement, the simulator material and contact (:class:`~nvmg_warp.export.mjcf.FlexMaterial`) and the
outputs. The CLI builds it once (``TOML < flags``), :meth:`MeshOptions.validate` checks every value
before any work starts, and the pipeline reads it; no flag is copied key by key, so none can be lost.

A TOML file holds these tables; any other table, and any unknown key, is a :class:`ConfigError`::

    [mesh]       resolution, target_tets, closest, up, scale, size, seed, device, for_sim, formats, dof
    [deform]     DeformConfig fields
    [material]   young [Pa], poisson, density [kg/m^3] or mass [kg], damping [s], dof
    [contact]    friction, solref, solimp, margin, radius, condim, selfcollide (FlexMaterial contact fields)
    [placement]  origin ("bottom" | "centroid" | "input"), pos [m] (3 numbers), euler [deg] (3) or quat (4, w x y z)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .config import DeformConfig, config_from_dict, config_to_dict, dumps_toml, loads_toml
from .errors import ConfigError, NvmgError

__all__ = ["MeshOptions", "Placement", "load_options", "options_to_toml", "CLOSEST_KINDS", "UP_AXES",
           "ORIGINS", "MATERIAL_KEYS", "RESOLUTION_RANGE", "TARGET_TETS_RANGE", "MAX_SEED"]

CLOSEST_KINDS = ("smooth", "neural")
UP_AXES = ("x", "y", "z")
ORIGINS = ("bottom", "centroid", "input")
#: Template resolutions accepted (voxels along the longest side). 512^3 is ~1.5e9 cells already.
RESOLUTION_RANGE = (4, 512)
#: Close-fit trim modes (MeshOptions.trim).
TRIM_MODES = ("auto", "on", "off")
#: How a tet budget is met (MeshOptions.budget_method): a coarser Kuhn grid, or a fine mesh coarsened by
#: checked edge collapses (:mod:`nvmg_warp.coarsen`); "auto" picks per source (see pipeline.mesh_source).
BUDGET_METHODS = ("grid", "coarsen", "auto", "graded", "graded_coarsen")
#: Tet budgets accepted: fewer than 48 tets is no longer a shape; more than 5e7 does not fit a host.
TARGET_TETS_RANGE = (48, 50_000_000)
MAX_SEED = 2**32 - 1
#: [material] keys; every other FlexMaterial field (friction, solref, radius, ...) is a [contact] key.
MATERIAL_KEYS = ("young", "poisson", "density", "mass", "damping", "dof", "elastic3d", "cellcount")
#: Keys of FlexMaterial that no table sets (appearance).
_NOT_CONFIGURABLE = ("rgba",)

#: Proper rotations taking the named axis onto +z (y-up: (x, y, z) -> (x, -z, y)).
UP_ROTATIONS = {
    "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "z": np.eye(3),
}


def _finite(name: str, v, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {v}")
    if positive and not v > 0:
        raise ConfigError(f"{name} must be > 0, got {v:g}")
    if nonneg and not v >= 0:
        raise ConfigError(f"{name} must be >= 0, got {v:g}")
    return v


def _vector(name: str, v, n: int) -> tuple[float, ...]:
    if isinstance(v, str) or not hasattr(v, "__len__") or len(v) != n:
        raise ConfigError(f"{name} must be {n} numbers, got {v!r}")
    return tuple(_finite(f"{name}[{i}]", x) for i, x in enumerate(v))


@dataclass(frozen=True)
class Placement:
    """Where the soft body sits in the user's world.

    Attributes:
        origin: Which point of the meshed shape becomes the body frame's origin: ``"bottom"`` (the
            centre of the bounding box's bottom face, so ``pos`` is where the body stands),
            ``"centroid"`` (the volume centroid) or ``"input"`` (the input's own origin, scaled).
            ``None``: ``"bottom"`` for simulation bodies, ``"input"`` for plain tet meshes.
        pos: Position of the body frame in the world [m], (3,).
        euler: Rotation of the body about its origin, extrinsic x-y-z Euler angles [deg], (3,);
            exclusive with ``quat``.
        quat: Rotation as a unit quaternion ``(w, x, y, z)``, (4,); normalised on use.
    """

    SECTION = "placement"

    origin: str | None = None
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    euler: tuple[float, float, float] | None = None
    quat: tuple[float, float, float, float] | None = None

    def validate(self) -> Placement:
        """Raise :class:`ConfigError` for a bad value; return ``self``."""
        if self.origin is not None and self.origin not in ORIGINS:
            raise ConfigError(f"placement.origin must be one of {', '.join(ORIGINS)}, got {self.origin!r}")
        _vector("placement.pos", self.pos, 3)
        if self.euler is not None and self.quat is not None:
            raise ConfigError("placement: give euler or quat, not both")
        if self.euler is not None:
            _vector("placement.euler", self.euler, 3)
        if self.quat is not None:
            q = np.asarray(_vector("placement.quat", self.quat, 4))
            if not np.linalg.norm(q) > 1e-9:
                raise ConfigError(f"placement.quat must be a non-zero quaternion, got {self.quat!r}")
        return self

    def rotation(self) -> np.ndarray:
        """The body's rotation matrix, (3, 3) float64 (identity when neither euler nor quat is set)."""
        if self.quat is not None:
            w, x, y, z = np.asarray(self.quat, dtype=np.float64) / np.linalg.norm(self.quat)
            return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                             [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                             [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        if self.euler is not None:
            ax, ay, az = np.radians(np.asarray(self.euler, dtype=np.float64))
            cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
            rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
            ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
            rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
            return rz @ ry @ rx
        return np.eye(3)


@dataclass(frozen=True)
class MeshOptions:
    """Every setting of a meshing job (``nvmg-warp mesh``, ``generate --for-sim``, ``generate_sim_body``).

    Attributes:
        resolution: Template voxels along the longest side; ``None``: 32, or chosen from
            ``target_tets`` when that is given.
        target_tets: Tet budget, met within +-10 % by a continuous cell size; exclusive with
            ``resolution``. ``--for-sim`` without either aims at 3000 tets.
        for_sim: Write the MuJoCo/FEM set (msh, scene xml, body xml, vtu, surface obj, json, png).
        formats: Tet-mesh formats to write (export registry names); without ``for_sim`` the first is
            the main file (default ``("vtu",)``); with ``for_sim`` they are written besides the set.
        closest: Voxel inputs: closest points from a smoothed voxel surface or the neural predictor.
        closest_weights: Checkpoint of the neural predictor (``None``: the shipped one).
        up: The input's up axis, rotated onto +z (MuJoCo's up).
        scale: Input units -> metres (0.001 for millimetres). ``None``: 1, and a body over 10 m or
            1 t is refused as a probable unit error (pass ``scale`` explicitly to keep it).
        size: Rescale so the longest bounding-box side is this many metres (after ``scale``).
        seed: Seed of the deformation noise (and of anything random), 0 .. 2^32-1.
        device: Warp device (``"cpu"``, ``"cuda:0"``); ``None``: the CPU.
        deform: Deformation weights and schedule.
        material: MuJoCo material and contact of the soft body.
        placement: Origin, position and rotation of the body.
        fit: Surfaces: the close-fit stage (peeled template, pinned sharp features, quality-kept snap;
            :func:`nvmg_warp.targets.fit_surface`); ``False``: the plain deformation.
        thin_parts: Surfaces: make one-voxel-thin parts two voxels thick before meshing.
        trim: Surfaces, close fit: take the distance band's dilation off the grid so grooves, gaps and
            holes narrower than a cell stay open (:func:`nvmg_warp.thin.trim_band`). ``"auto"``: fit both
            ways when the untrimmed fit bridges over the input and keep the one nearer to it (not under a
            tet budget, which counts the untrimmed template); ``"on"``: always; ``"off"``: never.
        budget_method: With ``target_tets``: ``"grid"`` (a coarser Kuhn grid, continuous cell size),
            ``"coarsen"`` (a fine close fit coarsened by checked edge collapses, :mod:`nvmg_warp.coarsen`) or
            ``"auto"``.
        check_steps: ``for_sim``: MuJoCo steps of the written scene as a check (0: compile check only).
        force: Batch reruns: redo items whose outputs exist with the same inputs and options.
        workers: Batch: local worker processes (``None``: all cores).
        scheduler: Batch: address of a Dask scheduler.
    """

    resolution: int | None = None
    target_tets: int | None = None
    for_sim: bool = False
    formats: tuple[str, ...] = ()
    closest: str = "smooth"
    closest_weights: str | None = None
    up: str = "z"
    scale: float | None = None
    size: float | None = None
    seed: int = 0
    device: str | None = None
    deform: DeformConfig = field(default_factory=DeformConfig)
    material: Any = None  # FlexMaterial; None -> FlexMaterial() (imported lazily: mjcf pulls xml + numpy only)
    placement: Placement = field(default_factory=Placement)
    fit: bool = True
    thin_parts: bool = False
    trim: str = "auto"
    budget_method: str = "grid"
    check_steps: int = 0
    force: bool = False
    workers: int | None = None
    scheduler: str | None = None

    SECTION = "mesh"

    def __post_init__(self):
        if self.material is None:
            from .export.mjcf import FlexMaterial

            object.__setattr__(self, "material", FlexMaterial())
        if isinstance(self.formats, str):
            object.__setattr__(self, "formats", (self.formats,))
        else:
            object.__setattr__(self, "formats", tuple(self.formats))

    def replace(self, **changes) -> MeshOptions:
        """Copy with ``changes`` applied."""
        return dataclasses.replace(self, **changes)

    @property
    def scale_value(self) -> float:
        """``scale`` as a number (1 when not given)."""
        return 1.0 if self.scale is None else float(self.scale)

    def validate(self, *, check_device: bool = True) -> MeshOptions:
        """Check every value before any work starts; raise :class:`ConfigError` naming the first bad one.

        Args:
            check_device: Also check that the device exists (imports Warp).
        """
        from .export import canonical_format

        if self.resolution is not None:
            if isinstance(self.resolution, bool) or not isinstance(self.resolution, (int, np.integer)):
                raise ConfigError(f"resolution must be an integer, got {self.resolution!r}")
            lo, hi = RESOLUTION_RANGE
            if not lo <= self.resolution <= hi:
                raise ConfigError(f"resolution must be in [{lo}, {hi}], got {self.resolution} "
                                  f"({_memory_note(self.resolution)})")
            _check_memory(int(self.resolution))
        if self.target_tets is not None:
            if isinstance(self.target_tets, bool) or not isinstance(self.target_tets, (int, np.integer)):
                raise ConfigError(f"target_tets must be an integer, got {self.target_tets!r}")
            lo, hi = TARGET_TETS_RANGE
            if not lo <= self.target_tets <= hi:
                raise ConfigError(f"target_tets must be in [{lo}, {hi}], got {self.target_tets}")
            if self.resolution is not None:
                raise ConfigError("give resolution or target_tets, not both")
        try:
            object.__setattr__(self, "formats", tuple(canonical_format(f) for f in self.formats))
        except NvmgError as exc:
            raise ConfigError(f"formats: {exc}") from None
        if self.closest not in CLOSEST_KINDS:
            raise ConfigError(f"closest must be one of {', '.join(CLOSEST_KINDS)}, got {self.closest!r}")
        if self.up not in UP_AXES:
            raise ConfigError(f"up must be one of {', '.join(UP_AXES)}, got {self.up!r}")
        if self.scale is not None:
            _finite("scale", self.scale, positive=True)
        if self.size is not None:
            _finite("size", self.size, positive=True)
        seed_ok = isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool)
        if not seed_ok or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        for name in ("fit", "thin_parts", "for_sim", "force"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.trim not in TRIM_MODES:
            raise ConfigError(f"trim must be one of {', '.join(TRIM_MODES)}, got {self.trim!r}")
        if self.budget_method not in BUDGET_METHODS:
            raise ConfigError(f"budget_method must be one of {', '.join(BUDGET_METHODS)}, got {self.budget_method!r}")
        if self.trim == "on" and self.target_tets is not None:
            raise ConfigError("trim 'on' cannot hold a tet budget (the budget counts the untrimmed template): "
                              "use trim 'auto' or 'off' with target_tets")
        if isinstance(self.check_steps, bool) or not isinstance(self.check_steps, int) or self.check_steps < 0:
            raise ConfigError(f"check_steps must be an integer >= 0, got {self.check_steps!r}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise ConfigError(f"workers must be an integer >= 1, got {self.workers!r}")
        try:
            self.material.validate()
        except ValueError as exc:
            raise ConfigError(f"material: {exc}") from None
        self.placement.validate()
        if check_device:
            validate_device(self.device)
        return self


def validate_device(device: str | None) -> str:
    """A valid Warp device name for ``device`` (``None`` -> ``"cpu"``), or :class:`ConfigError`."""
    if device is None:
        return "cpu"
    if not isinstance(device, str) or not device:
        raise ConfigError(f"device must be a name such as cpu or cuda:0, got {device!r}")
    from ._warp import resolve_device

    return resolve_device(device)


def _memory_bytes(resolution: int) -> int:
    from .voxelize import template_memory_bytes

    return int(template_memory_bytes(int(resolution)))


def _memory_note(resolution: int) -> str:
    return f"a {resolution}^3 template needs about {_memory_bytes(resolution) / 2**30:.3g} GiB"


def _check_memory(resolution: int) -> None:
    need = _memory_bytes(resolution)
    try:
        import os

        avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return
    # the estimate assumes every cell filled; real shapes fill 10-50 % of their grid (a 64^3 bunny used a
    # third of its estimate), so refuse only what would not fit even a quarter full
    if FILL_FRACTION_GUARD * need > 0.8 * avail:
        raise ConfigError(f"resolution {resolution}: {_memory_note(resolution)} when full, "
                          f"{FILL_FRACTION_GUARD * need / 2**30:.3g} GiB a quarter full: more than this machine's "
                          f"{avail / 2**30:.3g} GiB; use a lower --resolution")


#: Share of a grid's cells assumed filled by the memory guard of :meth:`MeshOptions.validate`.
FILL_FRACTION_GUARD = 0.25


# ------------------------------------------------------------------------------------------------ TOML


def _material_fields() -> tuple[set[str], set[str]]:
    from .export.mjcf import FlexMaterial

    names = {f.name for f in fields(FlexMaterial)}
    mat = {k for k in MATERIAL_KEYS if k in names}
    contact = names - mat - set(_NOT_CONFIGURABLE)
    return mat, contact


def _table(data: dict, section: str) -> dict:
    t = data.get(section, {})
    if not isinstance(t, dict):
        raise ConfigError(f"[{section}] must be a table")
    return t


def _material_from_tables(base, mat_table: dict, contact_table: dict):
    mat_keys, contact_keys = _material_fields()
    changes: dict[str, Any] = {}
    for section, table, allowed in (("material", mat_table, mat_keys), ("contact", contact_table, contact_keys)):
        for key, value in table.items():
            name = key.replace("-", "_")
            if name not in allowed:
                raise ConfigError(f"unknown key {section}.{key} (known: {', '.join(sorted(allowed))})")
            default = getattr(base, name)
            if name == "cellcount":
                if (not isinstance(value, (list, tuple)) or len(value) != 3
                        or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 2 for x in value)):
                    raise ConfigError(f"{section}.{key}: expected three integers >= 2, got {value!r}")
                value = tuple(value)
            elif isinstance(default, tuple) or name in ("solref", "solimp"):
                if not isinstance(value, (list, tuple)):
                    raise ConfigError(f"{section}.{key}: expected a list of numbers, got {value!r}")
                value = tuple(_finite(f"{section}.{key}", x) for x in value)
            elif isinstance(default, str) or name in ("dof", "selfcollide"):
                if not isinstance(value, str):
                    raise ConfigError(f"{section}.{key}: expected a string, got {value!r}")
            elif isinstance(default, bool):
                if not isinstance(value, bool):
                    raise ConfigError(f"{section}.{key}: expected a boolean, got {value!r}")
            elif name in ("condim", "priority", "elastic3d"):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ConfigError(f"{section}.{key}: expected an integer, got {value!r}")
            else:
                value = _finite(f"{section}.{key}", value)
            changes[name] = value
    try:
        return dataclasses.replace(base, **changes).validate()
    except ValueError as exc:
        raise ConfigError(f"material: {exc}") from None


_MESH_KEYS = {"resolution": int, "target_tets": int, "for_sim": bool, "formats": list, "closest": str,
              "closest_weights": str, "up": str, "scale": float, "size": float, "seed": int, "device": str,
              "check_steps": int, "workers": int, "fit": bool, "thin_parts": bool, "trim": str,
              "budget_method": str}


def load_options(path: str | Path | None = None, *, base: MeshOptions | None = None,
                 text: str | None = None) -> MeshOptions:
    """Read a TOML file (or ``text``) into :class:`MeshOptions` on top of ``base`` (or the defaults).

    Raises:
        ConfigError: Unreadable file, bad TOML, an unknown table or key, a wrongly typed value.
    """
    if text is None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config {p}: {exc.strerror or exc}") from None
    data = loads_toml(text)
    known = {"mesh", DeformConfig.SECTION, "material", "contact", Placement.SECTION}
    for section in data:
        if section not in known:
            raise ConfigError(f"unknown table [{section}] (known: {', '.join(sorted(known))})")
    opts = base or MeshOptions()
    changes: dict[str, Any] = {}
    for key, value in _table(data, "mesh").items():
        name = key.replace("-", "_")
        kind = _MESH_KEYS.get(name)
        if kind is None:
            raise ConfigError(f"unknown key mesh.{key} (known: {', '.join(sorted(_MESH_KEYS))})")
        if kind is float:
            value = _finite(f"mesh.{key}", value)
        elif kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise ConfigError(f"mesh.{key}: expected an integer, got {value!r}")
        elif kind is bool and not isinstance(value, bool):
            raise ConfigError(f"mesh.{key}: expected a boolean, got {value!r}")
        elif kind is str and not isinstance(value, str):
            raise ConfigError(f"mesh.{key}: expected a string, got {value!r}")
        elif kind is list:
            if not isinstance(value, list) or not all(isinstance(x, str) for x in value):
                raise ConfigError(f"mesh.{key}: expected a list of format names, got {value!r}")
            value = tuple(value)
        changes[name] = value
    if DeformConfig.SECTION in data:
        changes["deform"] = config_from_dict(DeformConfig, _table(data, DeformConfig.SECTION), base=opts.deform)
    if "material" in data or "contact" in data:
        changes["material"] = _material_from_tables(opts.material, _table(data, "material"),
                                                    _table(data, "contact"))
    if Placement.SECTION in data:
        pl = _table(data, Placement.SECTION)
        allowed = {f.name for f in fields(Placement)}
        pchanges: dict[str, Any] = {}
        for key, value in pl.items():
            if key not in allowed:
                raise ConfigError(f"unknown key placement.{key} (known: {', '.join(sorted(allowed))})")
            if key == "origin":
                if not isinstance(value, str):
                    raise ConfigError(f"placement.origin: expected a string, got {value!r}")
                pchanges[key] = value
            else:
                pchanges[key] = _vector(f"placement.{key}", value, 4 if key == "quat" else 3)
        changes["placement"] = dataclasses.replace(opts.placement, **pchanges).validate()
    return opts.replace(**changes)


def options_to_toml(opts: MeshOptions) -> str:
    """The resolved options as TOML (round-trips through :func:`load_options`)."""
    lines = ["[mesh]"]
    for name in _MESH_KEYS:
        v = getattr(opts, name)
        if v is None:
            continue
        if isinstance(v, tuple):
            lines.append(f"{name} = [{', '.join(repr(x).replace(chr(39), chr(34)) for x in v)}]")
        elif isinstance(v, bool):
            lines.append(f"{name} = {'true' if v else 'false'}")
        elif isinstance(v, str):
            lines.append(f'{name} = "{v}"')
        else:
            lines.append(f"{name} = {v!r}")
    lines.append("")
    text = "\n".join(lines) + "\n" + dumps_toml(opts.deform)
    mat_keys, contact_keys = _material_fields()
    mat = config_to_dict(opts.material)
    for section, keys in (("material", mat_keys), ("contact", contact_keys)):
        text += f"\n[{section}]\n"
        for k in sorted(keys):
            v = mat[k]
            if v is None:
                continue
            if isinstance(v, (tuple, list)):
                text += f"{k} = [{', '.join(repr(float(x)) for x in v)}]\n"
            elif isinstance(v, str):
                text += f'{k} = "{v}"\n'
            else:
                text += f"{k} = {v!r}\n"
    pl = opts.placement
    text += "\n[placement]\n" + (f'origin = "{pl.origin}"\n' if pl.origin else "")
    text += f'pos = [{", ".join(repr(float(x)) for x in pl.pos)}]\n'
    if pl.euler is not None:
        text += f"euler = [{', '.join(repr(float(x)) for x in pl.euler)}]\n"
    if pl.quat is not None:
        text += f"quat = [{', '.join(repr(float(x)) for x in pl.quat)}]\n"
    return text
