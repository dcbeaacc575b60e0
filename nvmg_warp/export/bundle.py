"""Output sets: every file of one meshing job, written all or nothing.

A set is written into a hidden staging folder beside the outputs (``OUTDIR/.NAME.partial.XXXX/``),
each file read back and checked there, and only when every file is done are they renamed into
``OUTDIR``, the quality report last. A failure, Ctrl-C or SIGTERM (:func:`nvmg_warp._io.install_signal_cleanup`)
therefore leaves no half set under the final names, and a set whose report exists is complete.

The quality report (``NAME.quality.json``) has the same layout for plain and simulation sets: the
:class:`~nvmg_warp.quality.QualityReport` fields at the top level, plus ``frame`` (the 4x4 map from the
input's coordinates to the written points), ``files``, ``job`` (the hash of inputs and options that
a rerun compares) and, for simulation sets, ``sim`` (material, mass, preparation, MuJoCo check).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from nvmg_warp._io import track_temporary, write_text_atomic
from nvmg_warp.errors import ExportError

from . import canonical_format, export, output_filename

__all__ = ["write_sim_outputs", "write_mesh_outputs", "staged_outputs", "prepare_output_dir", "json_default",
           "read_report"]


def json_default(o):
    """``json.dumps(default=...)`` for numpy scalars/arrays and paths."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def prepare_output_dir(outdir: str | os.PathLike) -> Path:
    """Create ``outdir`` if needed and check it is a writable folder; :class:`ExportError` otherwise."""
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise ExportError(f"output {outdir} exists and is not a folder")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot create output folder {outdir}: {exc.strerror or exc}") from None
    if not os.access(outdir, os.W_OK | os.X_OK):
        raise ExportError(f"output folder {outdir} is not writable")
    return outdir


@contextmanager
def staged_outputs(outdir: str | os.PathLike, name: str):
    """Yield ``(stage_dir, commit)``: write files into ``stage_dir``, then ``commit(order)`` moves them.

    ``commit(paths)`` renames the staged files (in the given order) into ``outdir`` and returns their
    final paths; files left uncommitted, and the staging folder, are removed on exit, whatever happens.
    """
    outdir = Path(outdir)
    prepare_output_dir(outdir)
    try:
        stage = Path(tempfile.mkdtemp(prefix=f".{name}.partial.", dir=outdir))
    except OSError as exc:
        raise ExportError(f"cannot write into {outdir}: {exc.strerror or exc}") from None

    def commit(paths: list[Path]) -> list[Path]:
        final = []
        for p in paths:
            dest = outdir / Path(p).name
            if dest.is_dir():
                raise ExportError(f"cannot write {dest}: a folder of that name exists")
            try:
                os.replace(p, dest)
            except OSError as exc:
                raise ExportError(f"cannot write {dest}: {exc.strerror or exc}") from None
            final.append(dest)
        return final

    try:
        with track_temporary(stage):  # a SIGTERM watchdog exit skips finally blocks: it removes it too
            yield stage, commit
    finally:
        # also on Ctrl-C and on SIGTERM, which nvmg_warp._io.install_signal_cleanup turns into an exception
        shutil.rmtree(stage, ignore_errors=True)


class _ChecksThread:
    """The MuJoCo checks of :func:`write_sim_outputs` on a second thread (started at construction).

    ``compile_steps``: :func:`~nvmg_warp.export.mujoco_check.compile_check` of the body; ``check_steps``:
    :func:`~nvmg_warp.export.mujoco_check.check_in_mujoco` of the written scene ``xml_path``.
    ``result()`` (after ``join()``) returns both reports (``None`` for a check not asked for) or
    re-raises the exception a check raised.
    """

    def __init__(self, body, xml_path: Path, *, check_steps: int, compile_steps: int):
        import threading

        self._out: tuple = (None, None)
        self._error: BaseException | None = None
        self._thread = None
        if check_steps <= 0 and compile_steps <= 0:
            return

        def work():
            from .mujoco_check import check_in_mujoco, compile_check

            try:
                compiled = compile_check(body, steps=compile_steps) if compile_steps > 0 else None
                rep = check_in_mujoco(body, steps=check_steps, xml_path=xml_path) if check_steps > 0 else None
                self._out = (compiled, rep)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread by result()
                self._error = exc

        self._thread = threading.Thread(target=work, name="nvmg-mujoco-check", daemon=True)
        self._thread.start()

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def result(self) -> tuple:
        if self._error is not None:
            raise self._error
        return self._out


def write_sim_outputs(body, outdir: str | os.PathLike, name: str | None = None, *,
                      formats: tuple[str, ...] | None = None, check_steps: int = 0,
                      preview: bool = True, job: dict | None = None, compile_steps: int = 0) -> dict[str, Path]:
    """Write the simulation files of ``body`` (a :class:`~nvmg_warp.sim.SimBody`) into ``outdir``.

    Files: ``NAME.msh`` (gmsh 4.1, MuJoCo-loadable), ``NAME.xml`` (stand-alone scene referencing
    ``NAME.msh``), ``NAME.body.xml`` (the flexcomp alone, for ``<include>``), ``NAME.vtu``,
    ``NAME_surface.obj``, ``NAME.quality.json``, ``NAME.png`` (preview), plus any extra formats
    named by :data:`~nvmg_warp.export.OUTPUT_SUFFIXES`.

    Args:
        body: The body.
        outdir: Output folder (created).
        name: Base name; default ``body.name``.
        formats: Extra formats besides the standard set (registry names or aliases).
        check_steps: If > 0, load the written ``NAME.xml`` with MuJoCo, step it that many times, store
            the report under ``sim.mujoco_check`` and raise :class:`ExportError` if it is not ``ok``.
        preview: Write ``NAME.png``.
        job: The job record stored under ``job`` in the report (hash, options).
        compile_steps: If > 0, :func:`~nvmg_warp.export.mujoco_check.compile_check` of the body (compile
            and step that many times; :class:`ExportError` if MuJoCo rejects it or it goes unstable),
            stored under ``sim.compile_check``: what ``generate_sim_body(check=True)`` does, here.

    Both MuJoCo checks run on a second thread while the other files are written (``mj_step`` releases
    the GIL: on two cores the check costs no wall time beside the writing); nothing is committed until
    they have passed.

    Returns:
        Mapping kind -> final path (``msh``, ``xml``, ``body_xml``, ``vtu``, ``surface``, ``quality``,
        ``png`` and the extra formats).
    """
    from .mjcf import check_msh_for_mujoco

    name = name or body.name
    mesh = body.to_tetmesh()
    extra = [canonical_format(f) for f in (formats or ())]
    with staged_outputs(outdir, name) as (stage, commit):
        staged: dict[str, Path] = {}
        staged["msh"] = export(mesh, stage / output_filename(name, "gmsh"), "gmsh")
        check_msh_for_mujoco(staged["msh"])
        msh = staged["msh"].name
        staged["xml"] = write_text_atomic(stage / f"{name}.xml", body.to_mjcf(scene=True, msh_file=msh))
        staged["body_xml"] = write_text_atomic(stage / f"{name}.body.xml", body.to_mjcf(scene=False, msh_file=msh))
        checks = _ChecksThread(body, staged["xml"], check_steps=check_steps, compile_steps=compile_steps)
        try:
            staged["vtu"] = export(mesh, stage / output_filename(name, "vtu"), "vtu")
            staged["surface"] = export(mesh, stage / output_filename(name, "obj"), "obj")
            for fmt in extra:
                if fmt in ("gmsh", "vtu", "obj"):
                    continue  # already in the set
                staged[fmt] = export(mesh, stage / output_filename(name, fmt), fmt)
            if preview:
                from .preview import render_preview

                staged["png"] = render_preview(mesh, stage / f"{name}.png", title=name)
        finally:
            checks.join()  # whatever happened here: the checks read the staged files
        compiled, rep = checks.result()  # re-raises what the checks raised
        if compiled is not None:  # where generate_sim_body(check=True) keeps it
            body.meta["compile_check"] = {k: compiled[k] for k in ("time_per_step_ms", "stiffness_finite", "finite")}
        report = dict(body.quality)
        sim = {"material": body.material.to_dict(), "mass_kg": body.mass, "volume_m3": body.volume,
               "tet_count": body.tet_count, "pos": list(body.pos), "meta": body.meta,
               "preparation": report.pop("preparation", None)}
        if rep is not None:
            sim["mujoco_check"] = rep
            if not rep["ok"]:
                raise ExportError(f"{name}.xml fails the MuJoCo check: {rep}")
        report["frame"] = body.meta.get("frame")
        report["sim"] = sim
        report["files"] = {k: p.name for k, p in staged.items()} | {"quality": f"{name}.quality.json"}
        if job is not None:
            report["job"] = job
        staged["quality"] = write_text_atomic(stage / f"{name}.quality.json",
                                              json.dumps(report, indent=2, default=json_default) + "\n")
        kinds = list(staged)
        final = commit([staged[k] for k in kinds])  # the report is last: a set with a report is whole
    return dict(zip(kinds, final))


def write_mesh_outputs(mesh, report: dict, outdir: str | os.PathLike, name: str, *,
                       formats: tuple[str, ...] = ("vtu",), job: dict | None = None) -> dict[str, Path]:
    """Write a plain tet mesh set: ``NAME.<format>`` for each format and ``NAME.quality.json``.

    Args:
        mesh: The :class:`~nvmg_warp.mesh.TetMesh`.
        report: The quality report dict (``QualityReport.to_dict()`` plus extras).
        outdir: Output folder (created).
        name: Base name.
        formats: Export formats (registry names or aliases); the first is the main mesh file.
        job: The job record stored under ``job`` in the report.

    Returns:
        Mapping format name (and ``"quality"``) -> final path.
    """
    fmts = [canonical_format(f) for f in (formats or ("vtu",))]
    with staged_outputs(outdir, name) as (stage, commit):
        staged: dict[str, Path] = {}
        for fmt in fmts:
            staged[fmt] = export(mesh, stage / output_filename(name, fmt), fmt)
        report = dict(report)
        report["files"] = {k: p.name for k, p in staged.items()} | {"quality": f"{name}.quality.json"}
        if job is not None:
            report["job"] = job
        staged["quality"] = write_text_atomic(stage / f"{name}.quality.json",
                                              json.dumps(report, indent=2, default=json_default) + "\n")
        kinds = list(staged)
        final = commit([staged[k] for k in kinds])
    return dict(zip(kinds, final))


def read_report(path: str | os.PathLike) -> dict | None:
    """The quality report at ``path`` as a dict, or ``None`` if it is missing or unreadable."""
    try:
        r = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return r if isinstance(r, dict) else None
