"""The meshing flags shared by ``mesh`` and ``generate --for-sim``, and the one argparse -> options step.

Precedence: dataclass defaults < ``--config`` TOML < flags. Flags that only mean something for a
simulation body (material, contact, placement, ``--check-steps``) are refused without ``--for-sim``
rather than ignored.
"""

from __future__ import annotations

import argparse
import dataclasses

from nvmg_warp.errors import ConfigError
from nvmg_warp.options import BUDGET_METHODS, CLOSEST_KINDS, ORIGINS, TRIM_MODES, UP_AXES, MeshOptions, load_options

from . import int_in

#: flag dest -> FlexMaterial field (material and contact flags)
_MATERIAL_FLAGS = {"young": "young", "poisson": "poisson", "density": "density", "mass": "mass",
                   "damping": "damping", "dof": "dof", "friction": "friction", "solref": "solref",
                   "solimp": "solimp", "margin": "margin", "solmix": "solmix", "contact_radius": "radius",
                   "contact_priority": "priority", "material_model": "elastic3d"}
#: --material-model name -> FlexMaterial.elastic3d
_MATERIAL_MODELS = {"svk": 0, "snh": 1}
_PLACEMENT_FLAGS = {"origin": "origin", "pos": "pos", "euler": "euler", "quat": "quat"}
_SIM_ONLY = tuple(_MATERIAL_FLAGS) + tuple(_PLACEMENT_FLAGS) + ("check_steps",)


def add_mesh_args(parser: argparse.ArgumentParser, *, batch: bool = True, steps_flag: str = "--steps",
                  outputs: bool = True) -> None:
    """Register the template, deformation, units, material, contact and placement flags.

    Args:
        parser: The subcommand's parser.
        batch: Add the folder-input flags (``--force --workers --scheduler``).
        steps_flag: Name of the deformation-steps flag (``generate`` has its own ``--steps``).
        outputs: Add ``--for-sim`` and ``--format``.
    """
    g = parser.add_argument_group("template and deformation")
    g.add_argument("--resolution", type=int_in(1), default=None,
                   help="voxels along the longest side, 4..512 (default 32; not with --target-tets)")
    g.add_argument("--target-tets", type=int_in(1), default=None,
                   help="tet budget, met within +-10%% by a continuous cell size (mesh --for-sim default: "
                        "3000; generate meshes the grid as generated unless given one)")
    g.add_argument(steps_flag, dest="deform_steps", type=int_in(0), default=None,
                   help="deformation steps (overrides the config)")
    g.add_argument("--no-fit", dest="fit", action="store_false", default=None,
                   help="surfaces: the plain deformation instead of the close fit (peeled template, pinned sharp "
                        "edges, quality-kept snap; about 2x closer, about 2x the deformation time)")
    g.add_argument("--trim", choices=TRIM_MODES, default=None,
                   help="surfaces, close fit: keep grooves and gaps narrower than a cell open (auto: where the "
                        "untrimmed fit bridges over them, not under a tet budget; default auto)")
    g.add_argument("--budget-method", dest="budget_method", choices=BUDGET_METHODS, default=None,
                   help="with a tet budget: grid (a coarser voxel grid), coarsen (a fine close fit coarsened by "
                        "checked edge collapses: tets near the surface, few inside) or auto (default grid)")
    g.add_argument("--thin-parts", action="store_true", default=None,
                   help="surfaces: make one-voxel-thin parts two voxels thick before meshing")
    g.add_argument("--closest", choices=CLOSEST_KINDS, default=None,
                   help="voxel inputs: closest points to a smoothed voxel surface (mesh default) or from the "
                        "shipped neural predictor (trained on 32^3 y-up grids of the shape families)")
    g.add_argument("--closest-weights", default=None, help="checkpoint of the neural predictor")
    g.add_argument("--config", default=None,
                   help="TOML with [mesh] [deform] [material] [contact] [placement] tables (flags override it)")
    g.add_argument("--print-config", action="store_true", help="print the resolved options as TOML and exit")
    u = parser.add_argument_group("units and placement")
    u.add_argument("--scale", type=float, default=None,
                   help="factor from input units to metres (0.001 for mm); without it a body over 10 m or 1 t "
                        "is refused as a probable unit error")
    u.add_argument("--size", type=float, default=None, help="rescale so the longest side is SIZE metres")
    u.add_argument("--up", choices=UP_AXES, default=None, help="the input's up axis, rotated onto +z (default z)")
    u.add_argument("--origin", choices=ORIGINS, default=None,
                   help="--for-sim: body frame origin at the bottom centre (default), volume centroid, or as input")
    u.add_argument("--pos", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="--for-sim: body position in the world [m]")
    u.add_argument("--euler", type=float, nargs=3, metavar=("RX", "RY", "RZ"), default=None,
                   help="--for-sim: body rotation, x-y-z Euler angles [deg]")
    u.add_argument("--quat", type=float, nargs=4, metavar=("W", "X", "Y", "Z"), default=None,
                   help="--for-sim: body rotation as a quaternion")
    m = parser.add_argument_group("material and contact (--for-sim)")
    m.add_argument("--young", type=float, default=None, help="Young's modulus [Pa] (default 1e6)")
    m.add_argument("--poisson", type=float, default=None, help="Poisson ratio in [0, 0.5) (default 0.3)")
    m.add_argument("--density", type=float, default=None, help="density [kg/m^3] (default 1000)")
    m.add_argument("--mass", type=float, default=None, help="total mass [kg] (overrides --density)")
    m.add_argument("--damping", type=float, default=None, help="elastic damping [s]")
    m.add_argument("--dof", default=None, help="MuJoCo flex dofs: full (every vertex), trilinear or quadratic")
    m.add_argument("--friction", type=float, default=None, help="sliding friction coefficient")
    m.add_argument("--solref", type=float, nargs=2, metavar=("A", "B"), default=None,
                   help="contact solref: timeconst dampratio, or -stiffness -damping (default: (2 dt, 1), dt from "
                        "the body's size and mass; see README 'Contact')")
    m.add_argument("--solimp", type=float, nargs=5, metavar=("D0", "D1", "WIDTH", "MID", "POWER"), default=None,
                   help="contact solimp (default: flat 0.9999, MuJoCo's maximum impedance)")
    m.add_argument("--margin", type=float, default=None, help="contact margin [m] (default 0)")
    m.add_argument("--material-model", choices=tuple(_MATERIAL_MODELS), default=None,
                   help="snh: Stable Neo-Hookean (default with --dof full), no inverted tets in thin parts under "
                        "a press, applied by nvmg_warp.export.mjcf.load_model (a plain MjModel.from_xml_path "
                        "simulates svk; see README); svk: Saint Venant-Kirchhoff (MJCF's own; the default with "
                        "--dof trilinear/quadratic)")
    m.add_argument("--contact-priority", type=int, default=None,
                   help="flex contact priority (default 1: the body's solref/solimp and friction win against "
                        "priority-0 geoms such as a floor or a finger)")
    m.add_argument("--solmix", type=float, default=None,
                   help="MuJoCo < 4.1 only (4.1 removed it): weight of the body's contact settings at equal "
                        "priority (default: not written)")
    m.add_argument("--contact-radius", type=float, default=None, help="flex collision radius [m]")
    m.add_argument("--check-steps", type=int_in(0), default=None,
                   help="--for-sim: load the written scene in MuJoCo and step it N times as a check")
    o = parser.add_argument_group("outputs")
    if not outputs:
        return
    o.add_argument("--for-sim", action="store_true",
                   help="write a MuJoCo-ready set (msh, scene xml, body xml, vtu, obj, png, json)")
    o.add_argument("--format", action="append", default=None, metavar="FMT",
                   help="tet mesh format (repeatable): vtu (default), msh (gmsh 4.1), gmsh22, abaqus, medit, "
                        "obj/stl/ply (surface); with --for-sim, written besides the set")
    if batch:
        o.add_argument("--force", action="store_true", help="folder input: redo items whose outputs are current")
        o.add_argument("--workers", type=int_in(1), default=None,
                       help="folder input: local worker processes (default: all cores)")
        o.add_argument("--scheduler", default=None,
                       help="folder input: address of a Dask scheduler to run the items on (needs [dask])")


def options_from_args(args: argparse.Namespace, *, base: MeshOptions | None = None) -> MeshOptions:
    """Build and validate the :class:`MeshOptions` of a command line (TOML first, flags on top)."""
    opts = base or MeshOptions()
    if getattr(args, "config", None):
        opts = load_options(args.config, base=opts)
    given = lambda k: getattr(args, k, None) is not None  # noqa: E731
    for_sim = bool(getattr(args, "for_sim", False)) or opts.for_sim
    if not for_sim:
        bad = [k for k in _SIM_ONLY if given(k)]
        if bad:
            flags = ", ".join("--" + k.replace("_", "-") for k in bad)
            raise ConfigError(f"{flags} only apply to simulation bodies: add --for-sim")
    changes = {"for_sim": for_sim}
    for k in ("resolution", "target_tets", "closest", "closest_weights", "up", "scale", "size", "device",
              "check_steps", "workers", "scheduler", "fit", "thin_parts", "trim", "budget_method"):
        if given(k):
            changes[k] = getattr(args, k)
    if given("seed"):
        changes["seed"] = args.seed
    if getattr(args, "format", None):
        fmts = [f.strip() for item in args.format for f in item.split(",") if f.strip()]
        changes["formats"] = tuple(fmts)
    if getattr(args, "force", False):
        changes["force"] = True
    if given("deform_steps"):
        changes["deform"] = opts.deform.replace(steps=args.deform_steps)
    mat = {field: (tuple(getattr(args, k)) if isinstance(getattr(args, k), list) else getattr(args, k))
           for k, field in _MATERIAL_FLAGS.items() if given(k)}
    if "elastic3d" in mat:
        mat["elastic3d"] = _MATERIAL_MODELS[mat["elastic3d"]]
    if mat:
        try:
            changes["material"] = dataclasses.replace(opts.material, **mat)
        except TypeError as exc:
            raise ConfigError(f"material: {exc}") from None
    pl = {field: (tuple(getattr(args, k)) if isinstance(getattr(args, k), list) else getattr(args, k))
          for k, field in _PLACEMENT_FLAGS.items() if given(k)}
    if pl:
        if "euler" in pl:
            pl.setdefault("quat", None)
        elif "quat" in pl:
            pl.setdefault("euler", None)
        changes["placement"] = dataclasses.replace(opts.placement, **pl)
    return opts.replace(**changes).validate()
