"""``nvmg-warp scene SPEC.toml -o OUTDIR``: several soft bodies and rigid objects in one MuJoCo scene.

SPEC.toml lists the soft bodies (``[[soft]]``: source file, size or scale, tet budget, position,
orientation, material and contact), rigid objects (``[[rigid]]``: box, sphere, capsule, cylinder,
ellipsoid or mesh; free, fixed or on an actuated slide) and two-finger grippers (``[[gripper]]``);
unknown tables and keys are errors (format: :func:`nvmg_warp.export.scene.load_scene_toml`). Each
soft body is meshed, and ``OUTDIR/NAME.xml`` (MuJoCo loads it unedited) is written with one
``BODY.msh`` per soft body, after MuJoCo compiled and stepped the scene (``--check-steps``).
"""

from __future__ import annotations

import argparse
import json
import sys

from . import add_common_args

EPILOG = """\
example SPEC.toml:
  [scene]
  name = "grasp"
  [[soft]]
  source = "bunny.obj"          # relative to SPEC.toml
  size = 0.07                   # longest side [m] (or scale = input units -> m)
  target_tets = 1500
  pos = [0, 0, 0]               # bottom centre of the body [m]; euler = [0, 0, 90] (deg) or quat
  material = {young = 2e5, poisson = 0.3, density = 1000}
  [[rigid]]
  name = "block"
  type = "box"                  # box sphere capsule cylinder ellipsoid mesh
  size = [0.02, 0.02, 0.02]     # MuJoCo size (half-extents)
  pos = [0.1, 0, 0.02]
  [[gripper]]                   # two fingers closing along x, a lift; actuators NAME_lift/_left/_right
  pos = [0, 0, 0.035]           # grasp centre [m]
  opening = 0.055               # open gap between the pads [m]
  reach = 0.045                 # palm height above the grasp centre [m]
  finger_force = 5.0            # per-finger force limit [N]
"""


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``scene``."""
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("spec", help="scene description (TOML): [scene], [[soft]], [[rigid]], [[gripper]]")
    parser.add_argument("-o", "--output", required=True, help="output folder (NAME.xml + one BODY.msh per soft body)")
    parser.add_argument("--check-steps", type=int, default=10,
                        help="MuJoCo steps the written scene must survive before it is moved into place "
                             "(default 10; 0: compile only)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_common_args(parser)


def run(args: argparse.Namespace) -> int:
    """Build the scene from the spec, write it, print a summary."""
    from nvmg_warp.errors import NvmgError
    from nvmg_warp.export.scene import load_scene_toml

    if args.check_steps < 0:
        raise NvmgError(f"--check-steps must be >= 0, got {args.check_steps}")

    def log(msg: str) -> None:
        # progress for a person watching; kept off captured stderr, where errors are one line
        if not args.quiet and not args.json and sys.stderr.isatty():
            print(msg, file=sys.stderr)

    scene = load_scene_toml(args.spec, device=args.device, log=log, seed=args.seed)
    paths = scene.write(args.output, check_steps=args.check_steps)
    summary = {
        "xml": str(paths["xml"]),
        "timestep_s": scene.timestep(),
        "soft": [{"name": s.name, "tets": int(len(s.tets)), "vertices": int(len(s.points)),
                  "mass_kg": float(getattr(s.body, "mass", float("nan"))), "file": str(paths[s.name]),
                  "pos": [float(x) for x in s.pos]} for s in scene.soft],
        "rigid": [{"name": r.name, "type": r.kind, "joint": r.joint, "pos": [float(x) for x in r.pos]}
                  for r in scene.rigid],
        "grippers": [{"name": g.name, "actuators": list(g.actuators), "pads": list(g.pad_geoms)}
                     for g in scene.grippers],
    }
    if args.json:
        print(json.dumps(summary))
        return 0
    for s in summary["soft"]:
        print(f"soft   {s['name']}: {s['tets']} tets, {s['mass_kg'] * 1e3:.1f} g -> {s['file']}")
    for r in summary["rigid"]:
        print(f"rigid  {r['name']}: {r['type']} ({r['joint']})")
    for g in summary["grippers"]:
        print(f"gripper {g['name']}: actuators {', '.join(g['actuators'])}")
    print(f"{summary['xml']} (time step {summary['timestep_s'] * 1e3:g} ms)")
    return 0
