"""Meshing jobs over files: one input -> one output set, and many inputs on local processes or Dask.

A job is ``(input file, output folder, MeshOptions)``. Its record in the quality report (``job``)
holds a SHA-256 over the input file's bytes, the resolved options and the package version, so a
rerun skips an item only when its set is complete and was made from the same input with the same
options (``force`` redoes it anyway).
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import numpy as np

from . import __version__
from ._prefetch import prefetch_imports
from .errors import InvalidMeshError, NvmgError
from .options import MeshOptions, options_to_toml

__all__ = ["list_inputs", "job_record", "is_done", "mesh_job", "run_batch", "prefetch_imports"]

#: Modules a job needs after voxelization (the deformation's kernels; export's meshio; the mesh path
#: itself needs no scipy since session 6) whose import takes CPU time: imported in a background thread
#: while the main thread runs the Warp kernels of voxelization and deformation (a Warp CPU launch
#: releases the GIL), so on two cores their import time is hidden. In the order they are needed.
#: ``NVMG_PREFETCH=0`` turns it off.
LATE_IMPORTS = ("nvmg_warp.closest", "nvmg_warp.optim", "meshio")
#: ... and those of a ``--for-sim`` set (the sim mesh's components, MuJoCo check, preview picture).
LATE_IMPORTS_SIM = ("scipy.sparse.csgraph", "mujoco", "nvmg_warp.export.raster", "PIL.ImageDraw")


def list_inputs(path: str | os.PathLike) -> list[Path]:
    """The input files of ``path``: the file itself, or the surface/voxel files of a folder (sorted)."""
    from .pipeline import VOXEL_SUFFIXES
    from .surface import SURFACE_SUFFIXES

    path = Path(path)
    if path.is_dir():
        items = sorted(p for p in path.iterdir()
                       if p.suffix.lower() in SURFACE_SUFFIXES + VOXEL_SUFFIXES and p.is_file())
        if not items:
            raise InvalidMeshError(f"{path}: folder holds no surface or voxel files "
                                   f"({', '.join(SURFACE_SUFFIXES + VOXEL_SUFFIXES)})")
        return items
    if not path.exists():
        raise InvalidMeshError(f"{path}: no such file or folder")
    return [path]


def job_record(path: Path, opts: MeshOptions) -> dict:
    """``{"hash", "input", "version"}`` of meshing ``path`` with ``opts``."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError as exc:
        raise InvalidMeshError(f"{path}: cannot read ({exc.strerror or exc})") from None
    job_opts = opts.replace(workers=None, scheduler=None, force=False)
    h.update(options_to_toml(job_opts).encode())
    h.update(__version__.encode())
    return {"hash": h.hexdigest(), "input": str(path), "version": __version__}


def is_done(path: Path, outdir: Path, opts: MeshOptions) -> bool:
    """Whether ``outdir`` holds the complete set of ``path`` made with these inputs and options."""
    from .export.bundle import read_report

    report = read_report(outdir / f"{path.stem}.quality.json")
    if report is None or not isinstance(report.get("job"), dict):
        return False
    if report["job"].get("hash") != job_record(path, opts)["hash"]:
        return False
    files = report.get("files") or {}
    return bool(files) and all((outdir / n).is_file() for n in files.values())


def mesh_job(path: str | os.PathLike, outdir: str | os.PathLike, opts: MeshOptions, *, callback=None) -> dict:
    """Mesh one input file into its output set; returns the summary of what was written.

    With ``opts.for_sim`` the set is the simulation set (:func:`~nvmg_warp.export.bundle.write_sim_outputs`),
    else the tet mesh in ``opts.formats`` (default vtu) and the quality report.
    """
    from .export.bundle import write_mesh_outputs, write_sim_outputs
    from .pipeline import generate_sim_body, load_source, mesh_source

    path, outdir = Path(path), Path(outdir)
    t0 = time.perf_counter()
    prefetch_imports(LATE_IMPORTS + (LATE_IMPORTS_SIM if opts.for_sim else ()), before=("nvmg_warp.kernels.winding",),
                     name="nvmg-prefetch-imports")
    job = job_record(path, opts)
    name = path.stem
    src = load_source(path, seed=opts.seed, device=opts.device)
    if opts.for_sim:
        from .export.mujoco_check import COMPILE_CHECK_STEPS

        # the compile check runs beside the file writing (write_sim_outputs), not before it
        body = generate_sim_body(src, opts, name=name, callback=callback, check=False)
        files = write_sim_outputs(body, outdir, name, formats=opts.formats, check_steps=opts.check_steps, job=job,
                                  compile_steps=COMPILE_CHECK_STEPS)
        prep = body.quality.get("preparation") or {}
        return job_summary(path, name, body.tet_count, body.meta.get("target_tets"), files,
                           time.perf_counter() - t0, body.quality, mass_kg=body.mass,
                           parts=prep.get("components", 1), dropped_tets=prep.get("dropped_tets", 0),
                           dropped_volume_share=prep.get("dropped_volume_share", 0.0))
    res, _, info = mesh_source(src, opts, target=opts.target_tets, deform=True, quality=True, callback=callback)
    mesh, frame = framed_mesh(res.mesh, opts)
    report = res.report.to_dict()
    report.update(frame=frame.tolist(), input=str(path), wall_time_s=time.perf_counter() - t0, **info)
    files = write_mesh_outputs(mesh, report, outdir, name, formats=opts.formats or ("vtu",), job=job)
    return job_summary(path, name, mesh.tet_count, opts.target_tets, files, report["wall_time_s"], report)


def framed_mesh(mesh, opts: MeshOptions):
    """``mesh`` mapped into the output frame of a plain (not ``for_sim``) run, and that map as a 4x4 matrix.

    Returns:
        ``(TetMesh, frame (4, 4) float64)``; the mesh itself when the map is the identity.
    """
    from .mesh import TetMesh
    from .pipeline import frame_transform

    a, b = frame_transform(mesh.points, opts, sim=False)
    if not (np.array_equal(a, np.eye(3)) and not b.any()):
        mesh = TetMesh(mesh.points @ a.T + b, mesh.tets, mesh.surface_faces)
        mesh.validate()
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = a, b
    return mesh, frame


def job_summary(path, name: str, tet_count: int, target_tets, files: dict, wall: float, quality: dict,
                **extra) -> dict:
    """The one-line summary of a finished item (what ``mesh --json`` lists and batch reruns compare)."""
    return {"input": str(path), "name": name, "tet_count": tet_count, "target_tets": target_tets,
            "files": {k: str(v) for k, v in files.items()}, "wall_time_s": wall,
            "inverted_tets": quality.get("inverted_tets"), "chamfer": quality.get("chamfer"),
            "tet_aspect_ratio_max": quality["tet_aspect_ratio"]["max"],
            "dihedral_min_deg": quality["dihedral_deg"]["min"],
            "tri_aspect_ratio_mean": quality["tri_aspect_ratio"]["mean"], **extra}


def _batch_item(path: str, outdir: str, opts: MeshOptions) -> tuple[str, object]:
    """One batch item, run in a worker: ``("ok", summary)`` or ``("error", message)``.

    Errors travel as text: exception objects with extra fields do not always unpickle.
    """
    try:
        return "ok", mesh_job(path, outdir, opts)
    except NvmgError as exc:
        return "error", str(exc)
    except Exception as exc:  # noqa: BLE001 - a crash in one item must not lose the others
        return "error", f"{type(exc).__name__}: {exc}"


def split_done(inputs, outdir: Path, opts: MeshOptions, progress=None) -> tuple[list, list]:
    """``(summaries of the items whose outputs are current ("skipped"), the inputs still to do)``.

    Nothing is skipped under ``opts.force``; ``progress()`` is called once per skipped item.
    """
    summaries, todo = [], []
    for p in map(Path, inputs):
        if not opts.force and is_done(p, outdir, opts):
            summaries.append({"input": str(p), "name": p.stem, "skipped": True})
            if progress:
                progress()
        else:
            todo.append(p)
    return summaries, todo


def run_batch(inputs: list[Path], outdir: str | os.PathLike, opts: MeshOptions, *, progress=None) -> tuple[list, list]:
    """Mesh many inputs on local processes or a Dask cluster; failed items are retried once.

    The options travel to the workers whole. Items whose complete set exists with the same job hash
    are skipped (``"skipped": True``) unless ``opts.force``.

    Returns:
        ``(summaries, failures)``.
    """
    from .batch import batch_eligible, mesh_files_batch
    from .data.distributed import Runner

    # On a CUDA device, surfaces under the plain deformation mesh many to a set of launches (nvmg_warp.batch:
    # the same meshes as one at a time); everything else goes through the per-item workers below.
    if opts.scheduler is None and any(batch_eligible(p, opts) for p in inputs):
        fast = [p for p in inputs if batch_eligible(p, opts)]
        rest = [p for p in inputs if not batch_eligible(p, opts)]
        s1, f1 = mesh_files_batch(fast, outdir, opts, workers=opts.workers, progress=progress)
        s2, f2 = run_batch(rest, outdir, opts, progress=progress) if rest else ([], [])
        return sorted(s1 + s2, key=lambda s: s["input"]), f1 + f2
    outdir = Path(outdir)
    summaries, todo = split_done(inputs, outdir, opts, progress)
    failures = []
    workers = opts.workers if opts.workers is not None else max(1, min(len(todo), os.cpu_count() or 1))
    with Runner(workers=workers, scheduler=opts.scheduler) as runner:
        for attempt in (1, 2):
            futures = {runner.submit(_batch_item, str(p), str(outdir), opts): p for p in todo}
            retry = []
            for fut in runner.as_completed(futures):
                status, value = fut.result()
                if status == "ok":
                    summaries.append(value)
                    if progress:
                        progress()
                elif attempt == 1:
                    retry.append(futures[fut])
                else:
                    failures.append({"input": str(futures[fut]), "error": value, "attempts": 2})
                    if progress:
                        progress()
            todo = retry
            if not todo:
                break
    summaries.sort(key=lambda s: s["input"])
    return summaries, failures
