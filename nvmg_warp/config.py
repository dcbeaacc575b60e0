"""Frozen configuration dataclasses and their TOML round trip (stdlib only).

Every config is a frozen dataclass of plain scalars (bool, int, float, str).  A TOML file holds one
table per config, named by the class's ``SECTION`` (``[deform]`` for :class:`DeformConfig`)::

    [deform]
    steps = 80
    weight_edge = 0.05

Unknown keys and wrongly typed values raise :class:`~nvmg_warp.errors.ConfigError`.  To add a config,
define a frozen dataclass with a ``SECTION`` class variable and a ``validate()`` method; the helpers
here (``config_from_dict``, ``load_config``, ``dumps_toml``) work on any of them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from .errors import ConfigError

try:  # Python >= 3.11
    import tomllib as _toml
except ModuleNotFoundError:  # pragma: no cover - 3.10
    try:
        import tomli as _toml  # type: ignore[no-redef]
    except ModuleNotFoundError:
        _toml = None

C = TypeVar("C")


@dataclass(frozen=True)
class DeformConfig:
    """Parameters of the physically robust deformation (paper Sec. 3.3, appendix A).

    Lengths are in units of the template's cell size (the optimiser works in that frame, so the
    weights do not depend on the resolution or on the input's scale), except ``noise_k0`` which, like
    the paper's ``k0 = 0.1``, is a fraction of the shape's longest bounding-box side (unit cube).

    Attributes:
        steps: Optimisation steps (paper: 80).
        learning_rate: Adam step size at step 0 [cells].
        learning_rate_final: Adam step size at the last step [cells]; geometric decay in between.
        weight_projection: Weight of the robust projection data term ``sum ||v - h(v) + k n||``.
        weight_edge: lambda_a, weight of ``sum ||v_i - v_j||^2`` over the unique volume edges.
        weight_laplacian: lambda_b, weight of the graph Laplacian term.
        laplacian_alpha: alpha, weight of the volume-graph Laplacian inside lambda_b (paper: 1).
        laplacian_beta: beta, weight of the surface-graph Laplacian inside lambda_b (paper: 0.5).
        weight_normal: lambda_c, weight of the normal consistency ``sum 1 - cos(n_i, n_j)``.
        weight_orientation: Weight of the orientation barrier (a flip guard: active only below v0).
        weight_distortion: Weight of the scale-invariant conformal AMIPS distortion
            ``sum_t ||J||_F^2 / (3 det(J)^(2/3)) - 1`` with ``J`` the map from the template tet: tets may
            move, rotate, shrink and grow freely but not distort; this term carries the tet quality.
        barrier_v0_ratio: v0 as a fraction of a template tet's det (= cell_size^3, i.e. 6 x volume).
        barrier_v0_ratio_final: v0 ratio at the last step (geometric schedule from ``barrier_v0_ratio``):
            a large v0 early keeps the tets well shaped while the surface moves, a small v0 late lets
            the surface reach the target.
        weight_projection_final: Data-term weight at the last step (geometric schedule).
        noise_k0: Initial noise scale k0 of the robust projection [fraction of the bbox longest side].
        noise_halving_steps: k is halved every this many steps (paper: 10).
        noise_free_steps: The last this many steps use k = 0 (0 = paper schedule).
        projection_eps: Smoothing length of the data-term norm ``sqrt(||r||^2 + eps^2)`` [cells].
        keep_fraction: Line-search safeguard: a step never lowers any tet's det below this fraction of
            its value at the start of the step, anywhere along the step (exact, so no tet can flip).
        min_det_ratio: Floor of the step bound: no step lowers a tet's det below this fraction of the
            template cell det (far above float32 round-off), so the guarantee survives float32.
        snap_final: After the last step, move the surface vertices onto their closest points as far as
            the flip-free bound allows.
        snap_rounds: Guarded rounds of that final snap (per-vertex fractions, then the exact global
            bound; 1 round with every vertex free is the plain guarded step of earlier versions).
        snap_max_aspect: With ``snap_final``: keep the snap from raising any tet's aspect ratio above this
            (0: unchecked).  The vertices of a spoiled tet move less, round by round
            (``snap_iterations``), from the pre-snap state; the result is never worse than not snapping.
        snap_min_dihedral: Likewise for the smallest dihedral angle [deg].
        snap_iterations: Rounds of that quality-kept snap.
        snap_self_intersections: The quality-kept snap also holds back the vertices of surface triangles
            it makes self-intersect.
        relaxation: Tangential relaxation of the targets, in [0, 1]: each surface vertex targets the
            closest point of ``v + relaxation * (mean of its surface neighbours - v)`` instead of that of
            ``v``, so the vertices even out along the surface while the data term pulls them onto it
            (0: the paper's closest point).
        check_gradient_eps: Finite-difference step of ``deform(check_gradients=True)`` [cells].
        flip_guard: Apply the exact flip-free step bound.  ``False`` only for ablations (paper table 3):
            tets may then invert and :func:`~nvmg_warp.optim.deform` returns them as they are.

    Defaults were chosen by measurement at 32^3 on the 15 dev meshes (``nvmg_warp.pipeline.mesh_surface``
    and its report; median / worst mesh).  The previous defaults (v0 ratio 0.8, w_o 100, w_p 5, no
    distortion, 80 steps, k0 0.1, final snap) gave tet AR max 4.39 / 15.2, min dihedral 12.6 / 4.2 deg,
    tri AR mean 1.28 / 1.44, Chamfer 6.7e-3 / 1.9e-2: the barrier with v0 at 80% of the cell det
    forbids the volume change the fit needs, and lowering v0 alone brings slivers back (AR max 8-30).
    Now the barrier is only a flip guard (v0 ratio 0.1) and the scale-invariant distortion term
    (w_d 3) carries the shape quality, so the data term can be stronger late (w_p 5 -> 20): tet AR max
    3.66 / 4.44, min dihedral 15.4 / 12.2 deg, tri AR mean 1.27 / 1.36, Chamfer 2.9e-3 / 1.2e-2 (marching
    cubes on the exact SDF at 32^3: 4.5e-3), 0 inverted tets, 0 self-intersections, 0 flipped triangles
    on every mesh.  ``k0 = 0.02`` (the paper's 0.1 is 3 cells of noise at 32^3) and ``lr_final = 5e-3``
    fit better; 60 steps fit as well as 80 (50: Chamfer 3.1e-3).  ``snap_final`` is off: snapping the
    surface onto its closest points lowers the Chamfer to ~2.5e-3 but brings slivers (AR max ~16)
    and self-intersections back.

    Fitting a given surface closely (issue 13) uses :func:`nvmg_warp.targets.fit_config`: these defaults
    plus ``relaxation = 1``, ``weight_projection_final = 20`` and the quality-kept snap
    (``snap_final``, ``snap_max_aspect = 4.5``, ``snap_min_dihedral = 12``), with the peeled template
    and feature targets of :func:`nvmg_warp.targets.fit_template` (``benchmarks/fidelity.py``).  With the
    plain template and closest points those settings do not pay (Chamfer 2.0e-3 vs 2.3e-3 on dev+CAD,
    cube-like meshes worse), so the defaults stay.
    """

    SECTION: ClassVar[str] = "deform"

    steps: int = 60
    learning_rate: float = 0.1
    learning_rate_final: float = 0.005
    weight_projection: float = 5.0
    weight_edge: float = 0.05
    weight_laplacian: float = 0.5
    laplacian_alpha: float = 1.0
    laplacian_beta: float = 0.5
    weight_normal: float = 0.05
    weight_orientation: float = 100.0
    weight_distortion: float = 3.0
    barrier_v0_ratio: float = 0.1
    barrier_v0_ratio_final: float = 0.1
    weight_projection_final: float = 20.0
    noise_k0: float = 0.02
    noise_halving_steps: int = 10
    noise_free_steps: int = 0
    projection_eps: float = 1e-3
    keep_fraction: float = 0.1
    min_det_ratio: float = 1e-3
    snap_final: bool = False
    snap_rounds: int = 1
    snap_max_aspect: float = 0.0
    snap_min_dihedral: float = 0.0
    snap_iterations: int = 4
    snap_self_intersections: bool = True
    relaxation: float = 0.0
    check_gradient_eps: float = 1e-2
    flip_guard: bool = True

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` for values outside their domain."""
        if self.steps < 0:
            raise ConfigError(f"deform.steps must be >= 0, got {self.steps}")
        if self.noise_halving_steps < 1:
            raise ConfigError(f"deform.noise_halving_steps must be >= 1, got {self.noise_halving_steps}")
        if self.snap_iterations < 1:
            raise ConfigError(f"deform.snap_iterations must be >= 1, got {self.snap_iterations}")
        if not (math.isfinite(self.snap_max_aspect) and self.snap_max_aspect >= 0):
            raise ConfigError(f"deform.snap_max_aspect must be finite and >= 0, got {self.snap_max_aspect}")
        if not (math.isfinite(self.snap_min_dihedral) and 0 <= self.snap_min_dihedral < 70.5):
            raise ConfigError(f"deform.snap_min_dihedral must be in [0, 70.5), got {self.snap_min_dihedral}")
        if self.snap_rounds < 1:
            raise ConfigError(f"deform.snap_rounds must be >= 1, got {self.snap_rounds}")
        if self.noise_free_steps < 0:
            raise ConfigError(f"deform.noise_free_steps must be >= 0, got {self.noise_free_steps}")
        for name in ("learning_rate", "learning_rate_final", "barrier_v0_ratio", "barrier_v0_ratio_final",
                     "min_det_ratio", "projection_eps", "check_gradient_eps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"deform.{name} must be finite and > 0, got {v}")
        for name in ("weight_projection", "weight_projection_final", "weight_edge", "weight_laplacian",
                     "laplacian_alpha", "laplacian_beta", "weight_normal", "weight_orientation", "weight_distortion",
                     "noise_k0"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"deform.{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.relaxation) and 0.0 <= self.relaxation <= 1.0):
            raise ConfigError(f"deform.relaxation must be in [0, 1], got {self.relaxation}")
        if not (0.0 < self.keep_fraction < 1.0):
            raise ConfigError(f"deform.keep_fraction must be in (0, 1), got {self.keep_fraction}")

    def replace(self, **changes: Any) -> DeformConfig:
        """Return a copy with ``changes`` applied (validated)."""
        return dataclasses.replace(self, **changes)

    def noise_scale(self, step: int) -> float:
        """Noise scale ``k`` at 0-based ``step`` [fraction of the bbox longest side]."""
        if step >= self.steps - self.noise_free_steps:
            return 0.0
        return self.noise_k0 * 0.5 ** (step // self.noise_halving_steps)

    def _geometric(self, step: int, first: float, last: float) -> float:
        if self.steps <= 1 or first == last or first <= 0.0 or last <= 0.0:
            return first if step < self.steps - 1 or self.steps <= 1 else last
        t = min(max(step / (self.steps - 1), 0.0), 1.0)
        return first * (last / first) ** t

    def learning_rate_at(self, step: int) -> float:
        """Adam step size at 0-based ``step`` [cells] (geometric from ``learning_rate`` to ``learning_rate_final``)."""
        return self._geometric(step, self.learning_rate, self.learning_rate_final)

    def barrier_v0_ratio_at(self, step: int) -> float:
        """Barrier threshold ratio at 0-based ``step`` (geometric schedule)."""
        return self._geometric(step, self.barrier_v0_ratio, self.barrier_v0_ratio_final)

    def weight_projection_at(self, step: int) -> float:
        """Data-term weight at 0-based ``step`` (geometric schedule)."""
        return self._geometric(step, self.weight_projection, self.weight_projection_final)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Return the fields of a config dataclass as a plain dict."""
    return {f.name: getattr(cfg, f.name) for f in fields(cfg)}


def config_from_dict(cls: type[C], data: dict[str, Any], *, base: C | None = None) -> C:
    """Build ``cls`` from ``data`` (a TOML table), on top of ``base`` or the defaults.

    Raises:
        ConfigError: for an unknown key or a value whose type does not match the field.
    """
    known = {f.name: f for f in fields(cls)}
    current = config_to_dict(base) if base is not None else {}
    for key, value in data.items():
        name = key.replace("-", "_")
        if name not in known:
            raise ConfigError(f"unknown key {cls.SECTION}.{key} (known: {', '.join(sorted(known))})")
        default = getattr(base, name) if base is not None else known[name].default
        current[name] = _coerce(f"{cls.SECTION}.{key}", value, type(default))
    try:
        return cls(**current)
    except TypeError as exc:  # pragma: no cover - defensive
        raise ConfigError(str(exc)) from exc


def _coerce(name: str, value: Any, kind: type) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected a boolean, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    return value


def loads_toml(text: str) -> dict[str, Any]:
    """Parse TOML text into a dict (raises :class:`ConfigError` on a syntax error)."""
    if _toml is None:  # pragma: no cover
        raise ConfigError("reading TOML needs Python >= 3.11 or the 'tomli' package")
    try:
        return _toml.loads(text)
    except Exception as exc:  # tomllib.TOMLDecodeError
        raise ConfigError(f"invalid TOML: {exc}") from exc


def load_config(path: str | Path, cls: type[C] = DeformConfig, *, base: C | None = None) -> C:
    """Read the ``[cls.SECTION]`` table of a TOML file into ``cls`` (missing table: defaults/``base``)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc}") from exc
    table = loads_toml(text).get(cls.SECTION, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{p}: [{cls.SECTION}] must be a table")
    return config_from_dict(cls, table, base=base)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(*configs: Any) -> str:
    """Write configs as TOML, one ``[SECTION]`` table each (round-trips through :func:`load_config`)."""
    out: list[str] = []
    for cfg in configs:
        out.append(f"[{cfg.SECTION}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in config_to_dict(cfg).items())
        out.append("")
    return "\n".join(out)
