"""MuJoCo MJCF for a tet mesh: a ``<flexcomp dim="3">`` soft body and a stand-alone drop scene.

Facts about MuJoCo 4.0.1 this module respects (measured, see issue 4):

* ``type="gmsh"`` reads MSH 4.1 (ascii/binary) and 2.2 ascii only; 4.1 needs one node block and one
  element block with node tags 1..N (:func:`check_msh_for_mujoco` enforces it before a file is
  referenced). meshio's 2.2 binary output fails to load.
* Flex elasticity needs ``integrator="discrete"`` (``implicit``/``implicitfast`` are compile errors,
  ``Euler``/``RK4`` go unstable at 2 ms); the CG solver is faster than Newton for a body dropped or at
  rest, Newton under a sustained hard contact (a press or a grasp; :class:`SceneOptions`).
* ``mass`` is spread uniformly over the vertices; we pass ``mass = density * volume``.
* ``damping="0"`` triggers the warning "flex is not rigid and has no ... passive forces"; the
  default damping is positive.

The body XML (:func:`body_mjcf`) is meant to be included in a user's model (``<include
file="NAME.body.xml"/>`` at the top level of their ``<mujoco>``); it carries the one ``<option>`` the
flex needs (:data:`BODY_OPTION`: ``integrator="discrete"``, ``iterations="2000"``) and says so in a
comment. The scene (:func:`scene_mjcf`) adds option, floor, light and camera. Contact and time step come
from :func:`contact_for_body`.

MuJoCo 4.1 (measured with 4.1.0) removed the per-flex ``<contact solmix>`` (its parser rejects the
attribute); the flex's contact wins against other geoms by ``priority="1"`` instead, which 3.x, 4.0 and
4.1 all accept, so one body file loads and behaves alike on 4.0.x and 4.1.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from nvmg_warp.errors import ExportError

__all__ = ["FlexMaterial", "SceneOptions", "FlexContact", "contact_for_body", "flexcomp_element", "body_mjcf",
           "scene_mjcf", "check_msh_for_mujoco", "write_mjcf", "register_builtin", "DIRECT_MAX_TETS",
           "DOF_CHOICES", "ELASTIC3D_TEXT", "load_model", "apply_elastic3d"]

#: Prefix of the ``<custom><text>`` marker that asks for MuJoCo's Stable Neo-Hookean model on flex NAME
#: (``ELASTIC3D_TEXT + NAME``, data ``"1"``): ``mjsFlex.elastic3d`` exists only in mjSpec, not in MJCF, so
#: the body file carries the request and :func:`load_model` / :func:`apply_elastic3d` carry it out.
ELASTIC3D_TEXT = "nvmg_elastic3d_"

#: Flex degrees of freedom MuJoCo offers for a tet body (flexcomp ``dof``): ``full`` (3 per vertex),
#: ``trilinear`` (24: the 8 corners of the bounding box), ``quadratic`` (81: a 3x3x3 box lattice).
DOF_CHOICES = ("full", "trilinear", "quadratic")

#: Above this many tets, :func:`write_mjcf` with ``mode="auto"`` references a .msh file instead of
#: writing the points and elements inline.
DIRECT_MAX_TETS = 2000


@dataclass(frozen=True)
class FlexMaterial:
    """Material and contact parameters of a flexcomp soft body (SI units).

    Defaults chosen by measurement (benchmarks/bench_sim.py, tests/test_sim.py): a 0.1 m body at
    1000 kg/m^3 with ``young=1e6`` (a soft rubber) holds its shape under its own weight, keeps every
    tet above 90 % of its rest volume when dropped from 5 cm, and its rest volume stays within 0.1 %
    of the exported volume. At ``2e5`` one of 22 benchmark bodies (random_urdfs/456, 450 tets)
    inverted a tet on impact and another dipped to 35 % of a tet's rest volume; at ``1e6`` the
    same body stays above 93 %, for about 1.4x the time per step.

    Attributes:
        young: Young's modulus [Pa]. Higher: stiffer, less sag; past ~1e7 Pa at a 2 ms step the
            discrete integrator needs a smaller timestep. Lower (< 2e4 Pa for 0.1 m bodies):
            visible sag and, with sharp features, inverted tets on impact.
        poisson: Poisson ratio [-], in [0, 0.5). Near 0.5 (incompressible) stiffens the volumetric
            response; 0.3 is rubber-like-but-compressible. Measured (docs/session9_sim.md, SNH, 1 MPa, 56 corpus
            bodies at 3000 tets): 0.45 stops the thin-part press failures (56/56 pass the 5 N press against 54/56
            at 0.3: the thin rod's inverted tets and the dog skin) at about the same CPU per step, but linear tets
            lock volumetrically in bending: a cantilever with 5 cells through its section deflects 0.68x of beam
            theory at 0.45 (0.78x at 0.4, 0.82x at 0.35) against 0.85x at 0.3, so bodies bend 1.5-3x stiffer than
            stated at 2-3 cells (0.32-0.47x). Uniaxial compression stays 0.99x at 0.45. So 0.3 stays the
            default; ``poisson=0.45`` is the lever for thin parts held under a load.
        damping: Rayleigh damping coefficient of the elasticity [s]. Kills elastic ringing after
            impact; must be > 0 (0 makes MuJoCo warn). Too high (> ~0.01) makes the body sluggish.
        density: Density [kg/m^3]; ``mass = density * volume`` unless ``mass`` is given.
        mass: Total mass [kg], overrides ``density``. MuJoCo spreads it uniformly per vertex.
        friction: Sliding friction coefficient [-] against other geoms.
        condim: Contact dimensionality (3: sliding friction).
        solref: Contact solver reference ``(timeconst [s], dampratio)`` or direct ``(-stiffness,
            -damping)``; ``None``: ``(2 dt, 1)`` for the step ``dt`` of :func:`contact_for_body` (the
            stiffest MuJoCo keeps stable). The old fixed ``(0.01, 1)`` let a plate through small bodies.
        radius: Collision radius of the flex vertices/elements [m]; ``None``: 2 % of the body's
            bounding-box diagonal, capped at 5 mm. The body rests ``radius`` above the floor, and a
            pressing body is stopped ``radius`` before the mesh surface.
        selfcollide: Flex self-collision mode; ``"none"`` (fast; a solid tet body does not need it).
        rgba: Colour.
        solimp: Contact impedance ``(dmin, dmax, width [m], midpoint, power)``; ``None``: 0.9999
            throughout (MuJoCo's maximum): the penetration under a steady load scales with
            ``(1 - imp) / imp^2``, 1e-4 here vs 0.05-0.12 with MuJoCo's default (0.9, 0.95, ...).
        margin: Contact margin [m]; ``None``: 0 (a margin makes the body hover above the floor).
        priority: Contact priority of the flex (flexcomp ``<contact priority>``, accepted by MuJoCo 3.x, 4.0
            and 4.1). Against a geom of lower priority (MuJoCo's default is 0: a user's finger, floor or
            plate) the flex's solref, solimp, friction and condim are used as they are, so its contact
            holds whatever the other geom says; at equal priority MuJoCo mixes the two (4.1:
            ``option/solmix`` average, friction by ``option/fricmix``, max by default). Default 1. Set
            ``friction`` to what the grasp should have: against a lower-priority finger it is not the
            larger of the two any more (it was under the 4.0 ``solmix`` weight).
        solmix: MuJoCo < 4.1 only: the flex's weight in the solref/solimp average at equal priority
            (MuJoCo 4.1 removed the per-flex and per-geom ``solmix``; :func:`flexcomp_element` refuses it
            there). ``None`` (default): not written. The body files used ``solmix="1000"`` until MuJoCo
            4.1 rejected it; ``priority`` does the same job on every version (measured: 4.0.1 and 4.1.0
            give the flex's solref/solimp exactly, where ``solmix`` 1000 gave 0.9998 for 0.9999).
        dof: MuJoCo flex parametrisation: ``"full"`` (3 dofs per vertex), ``"trilinear"`` (24 dofs: the
            bounding box's corners, vertices interpolated) or ``"quadratic"`` (81 dofs). The reduced
            ones are 10-100x faster per step and invert a tet only when the whole smooth map of the box
            folds (thin parts cannot collapse on their own), at the cost of local detail; collisions
            still use the full mesh. Measured (MuJoCo 4.0.1, issue 11): trilinear inverts no tet in the
            press or the 2000-step drop on 56/56 corpus bodies at 8 cm (0.3-2 ms/step), but it does not
            carry the stated material: a 4-cell cube pressed with 100 N (1 % strain for E = 1 MPa)
            compresses 0.04 % and bounces, under 1000 N its lattice expands; quadratic blows up
            (``mjWARN_BADQACC``) on 2 of 6 thin bodies at any step tried (2, 1, 0.5 ms). So ``full`` stays
            the default: the only one whose stiffness matches Young's modulus (cube 1.02x, 4 cells).
        cellcount: ``dof`` trilinear/quadratic: cells of the interpolation grid per axis (MuJoCo
            ``cellcount``, >= 3.8); ``None``: one cell. Measured (MuJoCo 4.1.0, session 5): a 4-cell cube
            with ``(4, 4, 4)`` trilinear cells compresses 0.46x the analytic strain at 1 % and collapses at
            10 % (19.9x); on the thin press failures (2, 2, 8) cells let the rod invert 190 tets: no lever.
        elastic3d: MuJoCo's 3-D material: 0 Saint Venant-Kirchhoff (MJCF's only one), 1 the experimental
            Stable Neo-Hookean, which MuJoCo offers through mjSpec alone (``mjsFlex.elastic3d``); the body
            file then carries a ``<custom><text name="nvmg_elastic3d_NAME" data="1"/>`` request, honoured by
            :func:`load_model` / :func:`apply_elastic3d` (a plain ``MjModel.from_xml_path`` ignores it and
            simulates SVK; the file's comment says so). ``None`` (default): Stable Neo-Hookean with
            ``dof="full"``, SVK with the interpolated dofs (where MuJoCo refuses SNH); :attr:`material_model`
            is the one used. Measured (session 5, MuJoCo 4.1.0, 8 cm, 3000 tets, 5 N press on the 7 thin press
            failures of docs/sim_table.md): SVK inverts tets in 6/7; SNH in 1/7 (the thin rod, 9 tets);
            SNH at E = 3 MPa in 0/7. It carries the stated modulus (4-cell cube 0.996x the analytic strain
            at 1 %, 0.94x at 10 %; SVK 1.02x / 1.22x). SVK's energy is zero for a mirrored tet (its Green
            strain ignores the sign of det F), so a tet pushed through its opposite face stays inverted
            at rest (session 6: the ``dm_dog_skin`` tip tet of the 5 cm drop, volume ratio -1.00); SNH's
            volume term resists it. Session 6 made SNH the default (docs/session6_sim.md).
    """

    young: float = 1e6
    poisson: float = 0.3
    damping: float = 1e-3
    density: float = 1000.0
    mass: float | None = None
    friction: float = 0.8
    condim: int = 3
    solref: tuple[float, float] | None = None
    radius: float | None = None
    selfcollide: str = "none"
    rgba: tuple[float, float, float, float] = (0.85, 0.45, 0.2, 1.0)
    solimp: tuple[float, float, float, float, float] | None = None
    margin: float | None = None
    solmix: float | None = None
    dof: str = "full"
    priority: int = 1
    cellcount: tuple[int, int, int] | None = None
    elastic3d: int | None = None

    @property
    def material_model(self) -> int:
        """The 3-D material used: :attr:`elastic3d`, or for ``None`` SNH (1) with full dofs, SVK (0) otherwise."""
        if self.elastic3d is not None:
            return int(self.elastic3d)
        return 1 if self.dof == "full" else 0

    def validate(self) -> FlexMaterial:
        """Raise ``ValueError`` naming the first out-of-range parameter; return ``self``."""
        if not self.young > 0:
            raise ValueError(f"young must be > 0 Pa, got {self.young}")
        if not 0.0 <= self.poisson < 0.5:
            raise ValueError(f"poisson must be in [0, 0.5), got {self.poisson}")
        if not self.damping >= 0:
            raise ValueError(f"damping must be >= 0, got {self.damping}")
        if self.mass is None and not self.density > 0:
            raise ValueError(f"density must be > 0 kg/m^3, got {self.density}")
        if self.mass is not None and not self.mass > 0:
            raise ValueError(f"mass must be > 0 kg, got {self.mass}")
        if self.radius is not None and not self.radius > 0:
            raise ValueError(f"radius must be > 0 m, got {self.radius}")
        if self.solref is not None:
            a, b = (float(x) for x in self.solref)
            if not ((a > 0 and b > 0) or (a < 0 and b <= 0)):
                raise ValueError(f"solref must be (timeconst > 0, dampratio > 0) or (-stiffness, -damping), "
                                 f"got {tuple(self.solref)}")
        if self.solimp is not None:
            si = tuple(float(x) for x in self.solimp)
            if len(si) != 5 or not (0 < si[0] < 1 and 0 < si[1] < 1 and si[2] >= 0 and 0 < si[3] < 1
                                    and si[4] >= 1):
                raise ValueError(f"solimp must be (dmin, dmax in (0,1), width >= 0 m, midpoint in (0,1), "
                                 f"power >= 1), got {tuple(self.solimp)}")
        if self.margin is not None and not self.margin >= 0:
            raise ValueError(f"margin must be >= 0 m, got {self.margin}")
        if self.solmix is not None and not self.solmix > 0:
            raise ValueError(f"solmix must be > 0, got {self.solmix}")
        if isinstance(self.priority, bool) or int(self.priority) != self.priority:
            raise ValueError(f"priority must be an integer, got {self.priority!r}")
        if self.cellcount is not None:
            cc = tuple(self.cellcount)
            if len(cc) != 3 or not all(int(c) == c and c >= 1 for c in cc):
                raise ValueError(f"cellcount must be 3 integers >= 1, got {self.cellcount!r}")
            if self.dof == "full":
                raise ValueError("cellcount needs dof='trilinear' or 'quadratic' (a grid of interpolation cells)")
        if self.elastic3d is not None and (isinstance(self.elastic3d, bool) or self.elastic3d not in (0, 1)):
            raise ValueError(f"elastic3d must be 0 (Saint Venant-Kirchhoff), 1 (Stable Neo-Hookean) or None "
                             f"(SNH with full dofs), got {self.elastic3d!r}")
        if self.elastic3d == 1 and self.dof != "full":
            raise ValueError("elastic3d=1 (Stable Neo-Hookean) needs dof='full' (MuJoCo: non-interpolated flexes)")
        if self.dof not in DOF_CHOICES:
            raise ValueError(f"dof must be one of {', '.join(DOF_CHOICES)}, got {self.dof!r}")
        return self

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready)."""
        return asdict(self)

    def with_(self, **kwargs) -> FlexMaterial:
        """Copy with fields replaced (``None`` values are ignored)."""
        return replace(self, **{k: v for k, v in kwargs.items() if v is not None})


@dataclass(frozen=True)
class SceneOptions:
    """Stand-alone scene settings.

    Attributes:
        timestep: Simulation step [s]; ``None``: the step :func:`contact_for_body` chooses for the
            body (2 ms for most bodies; smaller for small light bodies, whose contacts need it).
        integrator: Must be ``"discrete"`` for flex elasticity in MuJoCo 4.0.
        solver: ``"CG"`` (default) or ``"Newton"``. Measured (MuJoCo 4.1.0, 8 cm, 3000 tets, session 7,
            docs/session7_sim.md): in the 5 cm drop (mostly at rest) CG is 1.1-3.3x faster on 6 of 8 corpus
            bodies (Newton 2.3-2.8x faster on a thin skin and a wing); under a sustained hard contact (the
            5 N press, a grasp) Newton reaches the same result in 2-6 iterations where CG takes 800-1800,
            1.4-4.3x less CPU on 4 of 5 bodies. Use Newton for a body held in a gripper.
        gravity: Gravity vector [m/s^2].
        drop_height: Gap between the lowest vertex (minus radius) and the floor at t=0 [m].
        floor_size: Half-size of the floor plane [m]; ``None``: 5x the body size, at least 1 m.
        iterations: Solver iteration cap. The discrete integrator's effective-metric solve shares it;
            MuJoCo's default 100 is too few for stiff flex bodies (``mjWARN_INERTIA`` "effective-metric
            solve failed to converge" on every step at young >= 1e5 Pa for a 0.1 m body); 500 was
            enough at 500 tets but not for a 3000-tet thin part (a1 calf) at 5e5-1e6 Pa, which 2000
            fixes (measured, same time per step: CG stops at its tolerance, so the cap costs nothing
            when not needed).
        tolerance: Solver tolerance (MuJoCo's ``tolerance``; the discrete integrator's M+K solve shares
            it); ``None``: MuJoCo's default 1e-8. The flex elasticity's M+K solve is most of a step
            (measured, 3000-tet 8 cm cube, 2 ms: 2.4 ms/step without elasticity and contact, 8.4 ms with
            elasticity, 10 ms with both); 1e-5 saves 15-20 % of a drop step (10.1 -> 8.4 ms CPU, loaded
            machine) with the same drop and press outcome on the 3 bodies checked; not the default.
            Session 7: 1e-6 is 7-23 % cheaper on 8 of 8 corpus bodies with the same drop (and press on
            the two thin failures), for a 5-10x larger residual speed at rest (up to 0.3 mm/s); not the
            default either. The step's floor is MuJoCo's per-element work (~1.4 us a tet on this CPU:
            stiffness assembly and the Stable Neo-Hookean Hessians, rebuilt every step) plus the
            effective-metric solve; threads (``mju_threadpool``) do not help a single body.
    """

    timestep: float | None = None
    integrator: str = "discrete"
    solver: str = "CG"
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    drop_height: float = 0.05
    floor_size: float | None = None
    iterations: int = 2000
    tolerance: float | None = None


def _fmt(x: float) -> str:
    return format(float(x), ".9g")


def _vec(v) -> str:
    return " ".join(_fmt(x) for x in np.asarray(v, dtype=np.float64).ravel())


def auto_radius(points: np.ndarray) -> float:
    """Default collision radius [m]: 2 % of the bounding-box diagonal, capped at 5 mm."""
    p = np.asarray(points, dtype=np.float64)
    diag = float(np.linalg.norm(p.max(0) - p.min(0)))
    return float(min(0.005, max(0.02 * diag, 1e-5)))


#: Largest constraint impedance MuJoCo accepts (``mjMAXIMP``).
MAX_IMPEDANCE = 0.9999
#: Gripper of issue 11 the contact is designed for: it presses with max(PRESS_WEIGHTS body weights, PRESS_MIN_N).
PRESS_WEIGHTS = 3.0
PRESS_MIN_N = 5.0
#: Fewest vertices assumed to carry the press (a plate touching a pointed top).
CONTACT_VERTICES_MIN = 4
#: Time steps the rule chooses from [s] (the largest that meets the penetration budget).
TIMESTEPS = (0.002, 0.001, 0.0005, 0.00025, 0.0001)


class FlexContact(NamedTuple):
    """Contact parameters and time step of a flex body (:func:`contact_for_body`)."""

    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    margin: float
    radius: float
    timestep: float
    solmix: float | None
    penetration: float
    priority: int = 1


def contact_for_body(points: np.ndarray, tets: np.ndarray, material: FlexMaterial | None = None, *,
                     timestep: float | None = None, gravity: float = 9.81) -> FlexContact:
    """Flex contact (solref, solimp, margin, radius) and time step for a body of this size and mass.

    Why (MuJoCo's soft-constraint model, ``engine_core_constraint.c``): a contact's constrained
    acceleration is ``a = (1 - imp) a0 + imp a_ref`` with ``a_ref = -B v - K imp r``. Both the
    standard ``solref = (timeconst, dampratio)`` and the "direct" ``(-K, -B)`` form give *accelerations*,
    so the contact force is scaled by the effective mass of the contact, here one flex vertex of mass
    ``M / V``. A plate pushing with force ``F`` onto ``n`` vertices asks each for ``a0 = F V / (n M)``
    and settles at a penetration ``r = (1 - imp) / imp^2 * a0 / K``: with the old ``solref="0.01 1"`` and
    MuJoCo's default ``solimp`` (imp 0.9-0.95) that is 15 mm for an 8 cm bunny at 3000 tets and 6 N
    -- the plate passes through. ``K`` cannot be raised past ``1 / (2 dt)^2`` (MuJoCo clamps
    ``timeconst >= 2 dt``, and a stiffer explicit contact spring is unstable), so the levers are:

    1. the impedance: ``imp = 0.9999`` (MuJoCo's maximum) makes ``(1 - imp) / imp^2`` 1e-4 instead of
       0.05-0.12; the contact becomes nearly hard, the CG solver resolves it exactly;
    2. ``timeconst = 2 dt`` (the stiffest stable), critically damped;
    3. the time step: the largest of :data:`TIMESTEPS` whose predicted penetration ``r`` stays under
       the budget ``(radius + 2 % of the height) / 2`` for the design load ``F = max(3 body weights, 5 N)``
       on :data:`CONTACT_VERTICES_MIN` vertices (small, light bodies under the 5 N floor need the
       smaller steps);
    4. ``priority`` 1: when a user's geom (a gripper finger, the floor; MuJoCo's default priority 0)
       touches the flex, MuJoCo uses the flex's solref/solimp (and friction, condim) unmixed. (Until
       MuJoCo 4.0 this was ``solmix`` 1000, a weight in the average, which MuJoCo 4.1 removed.)
    5. the radius (2 % of the bounding-box diagonal, at most 5 mm) is the contact offset: a vertex is
       only past a plate once the penetration exceeds it; ``margin`` 0 (a margin > 0 would make the
       body hover above the floor).

    Explicit ``material.solref`` / ``solimp`` / ``margin`` / ``radius`` are kept as given.

    Args:
        points: Rest vertex positions [m], (V,3) float64.
        tets: (T,4) int.
        material: Material (mass or density, explicit contact overrides).
        timestep: Use this step [s] instead of choosing one (the prediction is made for it).
        gravity: |g| [m/s^2] for the design load.

    Returns:
        :class:`FlexContact` with ``penetration`` = predicted steady penetration [m] under the design load.
    """
    mat = material or FlexMaterial()
    p = np.asarray(points, dtype=np.float64)
    n_vert = max(int(len(np.unique(np.asarray(tets).ravel()))), 1)
    mass = mat.mass if mat.mass is not None else mat.density * abs(tet_mesh_volume(p, tets))
    ext = p.max(0) - p.min(0)
    height = float(max(ext[2], 1e-9))
    radius = float(mat.radius) if mat.radius is not None else auto_radius(p)
    solimp = tuple(float(x) for x in mat.solimp) if mat.solimp is not None else \
        (MAX_IMPEDANCE, MAX_IMPEDANCE, 0.001, 0.5, 2.0)
    imp = solimp[1]
    force = max(PRESS_WEIGHTS * mass * gravity, PRESS_MIN_N)
    a0 = force * n_vert / (min(CONTACT_VERTICES_MIN, n_vert) * max(mass, 1e-12))
    # half of what the press check tolerates (radius + 2 % of the height): the estimate assumes a
    # steady load; impact and a body that bulges under the plate add to it
    budget = 0.5 * (radius + 0.02 * height)

    def predicted(dt: float) -> float:
        if mat.solref is not None and mat.solref[0] < 0:
            k = -float(mat.solref[0]) / imp ** 2
        else:
            tc = max(float(mat.solref[0]) if mat.solref is not None else 0.0, 2 * dt)
            zeta = float(mat.solref[1]) if mat.solref is not None else 1.0
            k = 1.0 / (imp * imp * tc * tc * zeta * zeta)
        return (1 - imp) / (imp * imp) * a0 / k

    if timestep is None:
        dt = next((t for t in TIMESTEPS if predicted(t) <= budget), TIMESTEPS[-1])
    else:
        dt = float(timestep)
    solref = tuple(float(x) for x in mat.solref) if mat.solref is not None else (2 * dt, 1.0)
    margin = float(mat.margin) if mat.margin is not None else 0.0
    return FlexContact(solref=solref, solimp=solimp, margin=margin, radius=radius, timestep=dt,
                       solmix=None if mat.solmix is None else float(mat.solmix),
                       penetration=float(predicted(dt)), priority=int(mat.priority))


def tet_mesh_volume(points: np.ndarray, tets: np.ndarray) -> float:
    """Total signed volume [m^3]."""
    from nvmg_warp.mesh import signed_volumes

    return float(signed_volumes(points, tets).sum())


def flexcomp_element(name: str, points: np.ndarray, tets: np.ndarray, *, file: str | None = None,
                     material: FlexMaterial | None = None, pos=(0.0, 0.0, 0.0), quat=None,
                     timestep: float | None = None, contact: FlexContact | None = None) -> ET.Element:
    """The ``<flexcomp dim="3">`` element of a soft body.

    Args:
        name: Flexcomp name (unique in the model).
        points: Rest vertex positions [m] in the flexcomp frame, shape (V,3), float64.
        tets: Tets, shape (T,4), integer, 0-based.
        file: Path of a MuJoCo-loadable .msh (as written in the XML, relative to the model file);
            ``None`` writes ``type="direct"`` with inline ``point`` / ``element``.
        material: Material and contact parameters.
        pos: Position of the flexcomp frame [m].
        quat: Orientation of the flexcomp frame, unit quaternion ``(w, x, y, z)``; ``None``: identity.
        timestep: Time step [s] the contact is made for (solref timeconst = 2 steps); ``None``: the
            one :func:`contact_for_body` chooses.
        contact: Precomputed :func:`contact_for_body` result (overrides ``timestep``).

    Returns:
        An ``xml.etree.ElementTree.Element``.
    """
    mat = (material or FlexMaterial()).validate()
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets)
    mass = mat.mass if mat.mass is not None else mat.density * tet_mesh_volume(points, tets)
    if not mass > 0:
        raise ExportError(f"flexcomp {name}: non-positive mass {mass} (volume <= 0?)")
    c = contact if contact is not None else contact_for_body(points, tets, mat, timestep=timestep)
    attrs = {"name": name, "dim": "3", "pos": _vec(pos), "mass": _fmt(mass), "radius": _fmt(c.radius),
             "rgba": _vec(mat.rgba)}
    if quat is not None:
        q = np.asarray(quat, dtype=np.float64).ravel()
        if q.shape != (4,) or not np.isfinite(q).all() or not np.linalg.norm(q) > 0:
            raise ExportError(f"flexcomp {name}: quat must be 4 finite numbers (w x y z), not all 0; got {quat}")
        attrs["quat"] = _vec(q / np.linalg.norm(q))
    if mat.dof != "full":
        attrs["dof"] = mat.dof
        if mat.cellcount is not None:
            attrs["cellcount"] = " ".join(str(int(c)) for c in mat.cellcount)
    if file is None:
        attrs["type"] = "direct"
        attrs["point"] = " ".join(format(float(x), ".17g") for x in points.ravel())
        attrs["element"] = " ".join(str(int(i)) for i in tets.ravel())
    else:
        attrs["type"] = "gmsh"
        attrs["file"] = str(file)
    el = ET.Element("flexcomp", attrs)
    ET.SubElement(el, "elasticity", {"young": _fmt(mat.young), "poisson": _fmt(mat.poisson),
                                     "damping": _fmt(mat.damping)})
    contact = {"condim": str(int(mat.condim)), "friction": _fmt(mat.friction), "solref": _vec(c.solref),
               "solimp": _vec(c.solimp), "margin": _fmt(c.margin), "priority": str(int(c.priority)),
               "selfcollide": mat.selfcollide}
    if c.solmix is not None:
        if not flex_solmix_supported():
            raise ExportError(f"flexcomp {name}: MuJoCo {_mujoco_version_text()} has no flex solmix (removed in "
                              "4.1); the body's contact wins by its priority (FlexMaterial.priority, default 1)")
        contact["solmix"] = _fmt(c.solmix)
    ET.SubElement(el, "contact", contact)
    return el


def _mujoco_version_text() -> str | None:
    try:
        import mujoco
    except ModuleNotFoundError:
        return None
    return str(mujoco.__version__)


def mujoco_version() -> tuple[int, int] | None:
    """(major, minor) of the installed MuJoCo, ``None`` without it."""
    v = _mujoco_version_text()
    if v is None:
        return None
    parts = [int(x) for x in v.split(".")[:2] if x.isdigit()]
    return (parts + [0, 0])[0], (parts + [0, 0])[1]


def flex_solmix_supported() -> bool:
    """Whether the installed MuJoCo (or, without one, MuJoCo < 4.1) accepts a flex ``<contact solmix>``.

    MuJoCo 4.1 removed the per-flex and per-geom ``solmix`` (its XML parser rejects the attribute); the
    body files use ``priority`` instead, which every version accepts.
    """
    v = mujoco_version()
    return v is None or v < (4, 1)


def _elastic3d_custom(root: ET.Element, name: str, mat: FlexMaterial) -> None:
    """Add the Stable Neo-Hookean request of flex ``name`` (:data:`ELASTIC3D_TEXT`) to ``root``."""
    if not mat.material_model:
        return
    custom = root.find("custom")
    if custom is None:
        custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "text", {"name": ELASTIC3D_TEXT + name, "data": str(mat.material_model)})


def apply_elastic3d(spec) -> list[str]:
    """Carry out the body files' Stable Neo-Hookean requests on a ``mujoco.MjSpec``; return the flexes set.

    A user who builds a model from their own MJCF including ``NAME.body.xml`` calls
    ``spec = mujoco.MjSpec.from_file(path); apply_elastic3d(spec); model = spec.compile()``.
    """
    want = {t.name[len(ELASTIC3D_TEXT):]: int(t.data.strip() or 0) for t in spec.texts
            if t.name.startswith(ELASTIC3D_TEXT)}
    done = []
    for flex in spec.flexes:
        if want.get(flex.name):
            flex.elastic3d = want[flex.name]
            done.append(flex.name)
    missing = sorted(set(k for k, v in want.items() if v) - set(done))
    if missing:
        raise ExportError(f"Stable Neo-Hookean requested for flexes that are not in the model: {missing}")
    return done


def load_model(path: str | os.PathLike | None = None, *, xml: str | None = None):
    """Compile an MJCF (``path`` or ``xml`` text) the way the body files ask: ``mujoco.MjModel``.

    Without a Stable Neo-Hookean request (:data:`ELASTIC3D_TEXT`) this is ``MjModel.from_xml_path`` /
    ``from_xml_string``; with one it compiles through ``mujoco.MjSpec`` and sets ``elastic3d``.
    """
    import mujoco

    text = Path(path).read_text(encoding="utf-8") if xml is None else xml
    if ELASTIC3D_TEXT not in text and (path is None or "<include" not in text):
        return mujoco.MjModel.from_xml_path(str(path)) if xml is None else mujoco.MjModel.from_xml_string(xml)
    spec = mujoco.MjSpec.from_file(str(path)) if xml is None else mujoco.MjSpec.from_string(xml)
    apply_elastic3d(spec)
    return spec.compile()


def _tostring(root: ET.Element) -> str:
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


#: What an included body needs from the including model (:func:`body_mjcf` writes it as an ``<option>``).
#: Flex elasticity in MuJoCo 4.0 is integrated implicitly only by ``integrator="discrete"``: under the
#: default ``Euler`` a 3000-tet 0.1 m body at 1 MPa blows up in 7 steps (``Nan, Inf or huge value in
#: QACC``); ``implicit``/``implicitfast`` are compile errors. The M+K solve of the discrete integrator
#: shares the solver's iteration cap, and MuJoCo's default 100 leaves it unconverged on every step
#: (``mjWARN_INERTIA``); 2000 is a cap, not a cost (the solvers stop at their tolerance).
BODY_OPTION = {"integrator": "discrete", "iterations": "2000"}


def body_mjcf(name: str, points: np.ndarray, tets: np.ndarray, *, file: str | None = None,
              material: FlexMaterial | None = None, pos=(0.0, 0.0, 0.0), quat=None,
              timestep: float | None = None, option: bool = True) -> str:
    """MJCF with the flexcomp alone, for ``<include file="NAME.body.xml"/>`` in a user's model.

    Args:
        name: Flexcomp name.
        points: Rest vertex positions [m] in the flexcomp frame, (V,3) float64.
        tets: (T,4) int.
        file: .msh reference or ``None`` (inline).
        material: Material and contact parameters.
        pos: Flexcomp position [m] in the user's world.
        quat: Flexcomp orientation ``(w, x, y, z)``.
        timestep: Time step [s] the contact is made for (``None``: :func:`contact_for_body`'s).
        option: Carry ``<option integrator="discrete" iterations="2000"/>`` (:data:`BODY_OPTION`), what
            the body needs to stay stable in a model with MuJoCo's default options. MJCF merges
            ``<option>`` elements in document order, so this sets the including model's integrator
            and iteration cap unless a later ``<option>`` overrides them (a comment in the file says so).

    Returns:
        ``<mujoco>`` text with the option (if asked) and ``<worldbody><flexcomp/></worldbody>``.
    """
    mat = (material or FlexMaterial()).validate()
    c = contact_for_body(np.asarray(points, dtype=np.float64), tets, mat, timestep=timestep)
    root = ET.Element("mujoco", {"model": f"{name}_body"})
    root.append(ET.Comment(
        f" Soft body {name}: MuJoCo flexcomp dim=3 ({len(tets)} tets). Needs integrator=\"discrete\" (flex "
        f"elasticity; Euler blows up, implicit/implicitfast do not compile) and an iteration cap >= 2000 for "
        f"the M+K solve; the <option> below sets both in the including model unless a later <option> "
        f"overrides them. Contact made for timestep <= {c.timestep:g} s (solref timeconst = 2 steps; "
        f"MuJoCo raises it to 2 x a larger timestep, softening the contact). "))
    if mat.material_model:
        root.append(ET.Comment(
            f" Material: Stable Neo-Hookean requested (custom text {ELASTIC3D_TEXT}{name}); MJCF cannot express it, "
            f"so compile with nvmg_warp.export.mjcf.load_model(path) or call apply_elastic3d(spec) on a "
            f"mujoco.MjSpec; a plain MjModel.from_xml_path simulates Saint Venant-Kirchhoff instead, whose "
            f"tets can invert where a thin part folds or a tip is pushed through (SVK's energy is zero for a "
            f"mirrored tet). "))
    if option:
        ET.SubElement(root, "option", dict(BODY_OPTION))
    wb = ET.SubElement(root, "worldbody")
    wb.append(flexcomp_element(name, points, tets, file=file, material=mat, pos=pos, quat=quat, contact=c))
    _elastic3d_custom(root, name, mat)
    return _tostring(root)


def _rotate(points: np.ndarray, quat) -> np.ndarray:
    """Points rotated by the unit quaternion ``quat = (w, x, y, z)``, (V,3) float64."""
    q = np.asarray(quat, dtype=np.float64).ravel()
    if q.shape != (4,) or not np.isfinite(q).all() or not np.linalg.norm(q) > 0:
        raise ExportError(f"quat must be 4 finite numbers (w x y z), not all 0; got {quat}")
    w, x, y, z = q / np.linalg.norm(q)
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return np.asarray(points, dtype=np.float64) @ r.T


def rest_position(points: np.ndarray, *, radius: float, drop_height: float) -> np.ndarray:
    """Flexcomp ``pos`` [m], shape (3,), float64, that rests the body on the floor.

    The body is centred over the origin with its lowest point (minus the collision radius)
    ``drop_height`` above the floor z=0.
    """
    p = np.asarray(points, dtype=np.float64)
    lo, hi = p.min(0), p.max(0)
    c = 0.5 * (lo + hi)
    return np.array([-c[0], -c[1], -lo[2] + radius + drop_height])


def scene_root(name: str, timestep: float, options: SceneOptions, *, compiler: dict | None = None):
    """The ``<mujoco>`` root of a stand-alone scene; returns ``(root, asset)``.

    It holds the option (``timestep`` [s], integrator, solver, iterations, gravity), the offscreen
    size and the checker floor material.

    Shared by :func:`scene_mjcf` and :class:`nvmg_warp.export.scene.Scene` (``compiler``: attributes
    of a ``<compiler>`` element, e.g. ``{"angle": "degree"}``).
    """
    root = ET.Element("mujoco", {"model": name})
    if compiler:
        ET.SubElement(root, "compiler", compiler)
    opt = {"timestep": _fmt(timestep), "integrator": options.integrator, "solver": options.solver,
           "iterations": str(int(options.iterations)), "gravity": _vec(options.gravity)}
    if options.tolerance is not None:
        opt["tolerance"] = _fmt(options.tolerance)
    ET.SubElement(root, "option", opt)
    ET.SubElement(root, "visual").append(ET.Element("global", {"offwidth": "1280", "offheight": "960"}))
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", {"name": "grid", "type": "2d", "builtin": "checker", "width": "512",
                                     "height": "512", "rgb1": ".2 .3 .4", "rgb2": ".3 .4 .5"})
    ET.SubElement(asset, "material", {"name": "grid", "texture": "grid", "texrepeat": "8 8",
                                      "reflectance": "0.1"})
    return root, asset


def scene_mjcf(name: str, points: np.ndarray, tets: np.ndarray, *, file: str | None = None,
               material: FlexMaterial | None = None, options: SceneOptions | None = None,
               extra_bodies: list[ET.Element] | None = None, pos=None, quat=None) -> str:
    """A complete scene: discrete integrator + CG, floor plane, light, camera, the body dropped.

    Args:
        name: Model and flexcomp name.
        points: Rest vertex positions [m], (V,3) float64 (see :func:`flexcomp_element`).
        tets: (T,4) int.
        file: .msh reference or ``None`` (inline), see :func:`flexcomp_element`.
        material: Material and contact parameters.
        options: Scene settings (timestep, drop height, ...).
        extra_bodies: More worldbody children (rigid bodies, other flexcomps).
        pos: Flexcomp position [m]; default :func:`rest_position` with ``options.drop_height``.
        quat: Flexcomp orientation ``(w, x, y, z)``; the default ``pos`` rests the rotated body.

    Returns:
        MJCF text that ``mujoco.MjModel.from_xml_string`` (or ``from_xml_path`` beside ``file``) loads.
    """
    mat = (material or FlexMaterial()).validate()
    opt = options or SceneOptions()
    if opt.integrator != "discrete":
        raise ExportError(f"integrator {opt.integrator!r}: MuJoCo 4.0 flex elasticity needs 'discrete'")
    points = np.asarray(points, dtype=np.float64)
    contact = contact_for_body(points, tets, mat, timestep=opt.timestep)
    radius = contact.radius
    if pos is None:
        pos = rest_position(points if quat is None else _rotate(points, quat), radius=radius,
                            drop_height=opt.drop_height)
    size = float(np.linalg.norm(points.max(0) - points.min(0)))
    floor = opt.floor_size if opt.floor_size is not None else max(1.0, 5 * size)
    root, _ = scene_root(name, contact.timestep, opt)
    wb = ET.SubElement(root, "worldbody")
    ET.SubElement(wb, "light", {"pos": _vec([0, 0, 3 * max(size, 0.3)]), "dir": "0 0 -1",
                                "directional": "true"})
    ET.SubElement(wb, "geom", {"name": "floor", "type": "plane", "size": _vec([floor, floor, 0.1]),
                               "material": "grid", "friction": _fmt(mat.friction)})
    d = max(size, 0.05)
    ET.SubElement(wb, "camera", {"name": "side", "pos": _vec([0, -2.2 * d, 1.0 * d]),
                                 "xyaxes": "1 0 0 0 0.42 0.91"})
    wb.append(flexcomp_element(name, points, tets, file=file, material=mat, pos=pos, quat=quat,
                               contact=contact))
    for b in extra_bodies or []:
        wb.append(b)
    _elastic3d_custom(root, name, mat)
    return _tostring(root)


def check_msh_for_mujoco(path: str | os.PathLike) -> None:
    """Refuse a .msh that MuJoCo 4.0's gmsh reader would reject or misread.

    Accepted: MSH 4.1 ascii or binary with one node block and one element block of tets and node tags
    1..N; MSH 2.2 ascii holding tets only. Refused: 2.2 with triangles ("Invalid node tag" in
    MuJoCo), MSH 2.2 binary (meshio's fails to load), other versions, several 4.1 blocks.

    Raises:
        ExportError: With the reason.
    """
    path = Path(path)
    with open(path, "rb") as fh:
        head = fh.read(256)
    lines = head.split(b"\n")
    if not lines or lines[0].strip() != b"$MeshFormat" or len(lines) < 2:
        raise ExportError(f"{path}: not a gmsh file")
    fields = lines[1].split()
    version, ftype = fields[0].decode(), int(fields[1])
    if version.startswith("2.2"):
        if ftype != 0:
            raise ExportError(f"{path}: MSH 2.2 binary does not load in MuJoCo 4.0; write MSH 4.1 (default)")
        text = path.read_text(encoding="ascii", errors="replace").split("\n")
        try:
            j = text.index("$Elements")
            n = int(text[j + 1])
            types = {int(line.split()[1]) for line in text[j + 2: j + 2 + n]}
        except (ValueError, IndexError) as exc:
            raise ExportError(f"{path}: malformed MSH 2.2 $Elements") from exc
        if types != {4}:
            raise ExportError(f"{path}: MuJoCo reads only 4-node tets from MSH 2.2 (element types {sorted(types)}); "
                              "write it with surface=False")
        return
    if not version.startswith("4.1"):
        raise ExportError(f"{path}: MSH {version} is not read by MuJoCo (4.1 or 2.2 ascii only)")
    if ftype != 0:
        return  # binary 4.1 loads; block structure not parsed here
    text = path.read_text(encoding="ascii", errors="replace").split("\n")
    try:
        i = text.index("$Nodes")
        n_blocks, n_nodes, tmin, tmax = (int(x) for x in text[i + 1].split())
        j = text.index("$Elements")
        e_blocks = int(text[j + 1].split()[0])
        e_dim, e_type = (int(x) for x in text[j + 2].split()[:3:2])
    except (ValueError, IndexError) as exc:
        raise ExportError(f"{path}: malformed MSH 4.1 ($Nodes/$Elements)") from exc
    if n_blocks != 1 or e_blocks != 1:
        raise ExportError(f"{path}: MuJoCo needs exactly one node block and one element block "
                          f"(found {n_blocks} and {e_blocks})")
    if (tmin, tmax) != (1, n_nodes):
        raise ExportError(f"{path}: node tags must be 1..{n_nodes}, found {tmin}..{tmax}")
    if (e_dim, e_type) != (3, 4):
        raise ExportError(f"{path}: the element block must hold 4-node tets (dim 3, type 4), "
                          f"found dim {e_dim} type {e_type}")


def write_mjcf(mesh, path: str | os.PathLike, *, name: str | None = None, mode: str = "auto",
               scene: bool = True, material: FlexMaterial | None = None,
               options: SceneOptions | None = None, msh_file: str | None = None) -> Path:
    """Write an MJCF (scene or body) for ``mesh``; in ``gmsh`` mode it references ``msh_file``.

    Args:
        mesh: TetMesh-like (points [m], tets).
        path: Destination .xml.
        name: Flexcomp/model name; default the file stem.
        mode: ``"direct"`` (inline), ``"gmsh"`` (reference ``msh_file``, which must exist beside
            ``path`` or be absolute and pass :func:`check_msh_for_mujoco`) or ``"auto"``
            (gmsh when ``msh_file`` is given, else direct).
        scene: Stand-alone scene (True) or flexcomp alone (False).
        material: See :class:`FlexMaterial`.
        options: See :class:`SceneOptions`.
        msh_file: The .msh reference for gmsh mode, as written into the XML.

    Returns:
        ``Path(path)``.
    """
    from nvmg_warp._io import write_text_atomic

    from .meshio_io import as_tetmesh

    tm = as_tetmesh(mesh)
    path = Path(path)
    name = name or path.name.split(".")[0]
    if mode == "auto":
        mode = "gmsh" if msh_file is not None else "direct"
    if mode == "gmsh":
        if msh_file is None:
            raise ExportError("mode='gmsh' needs msh_file")
        target = Path(msh_file) if Path(msh_file).is_absolute() else path.parent / msh_file
        check_msh_for_mujoco(target)
        file = msh_file
    elif mode == "direct":
        file = None
    else:
        raise ExportError(f"unknown MJCF mode {mode!r}: use 'auto', 'direct' or 'gmsh'")
    if scene:
        text = scene_mjcf(name, tm.points, tm.tets, file=file, material=material, options=options)
    else:
        text = body_mjcf(name, tm.points, tm.tets, file=file, material=material)
    return write_text_atomic(path, text)


def _write_mjcf_registry(mesh, path: Path, **kwargs) -> None:
    name = kwargs.pop("name", None) or "body"
    text = scene_mjcf(name, mesh.points, mesh.tets, file=None, material=kwargs.get("material"),
                      options=kwargs.get("options"))
    Path(path).write_text(text, encoding="utf-8")


def _check_mjcf(mesh, path, **_):
    try:
        import mujoco
    except ModuleNotFoundError:
        return
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        raise ExportError(f"MuJoCo rejects {path}: {exc}") from exc
    if model.nflex != 1 or int(model.flex_elemnum[0]) != len(mesh.tets):
        raise ExportError(f"MuJoCo model from {path} has {model.nflex} flexes / wrong element count")
    if not np.isfinite(model.flex_stiffness).all():
        raise ExportError(f"{path}: non-finite flex stiffness (degenerate tets)")


def register_builtin() -> None:
    """Register ``mjcf`` (.xml, stand-alone scene with the mesh inline) with :mod:`nvmg_warp.export`."""
    from . import register_exporter

    register_exporter("mjcf", ".xml", _write_mjcf_registry, check=_check_mjcf,
                      description="MuJoCo scene, flexcomp type=direct (compiled as a check)")
