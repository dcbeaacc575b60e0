"""Mesh-quality tables: the ``*.quality.json`` reports of a folder (or its tet meshes, measured) as rows.

What ``nvmg-warp eval quality DIR`` prints. A report written by the mesher (plain or ``--for-sim``:
both keep the quality report at the top level) is read as it is; a tet mesh without a report beside
it is measured with :func:`nvmg_warp.quality.quality_report`.
"""

from __future__ import annotations

import json
from pathlib import Path

from nvmg_warp.errors import EvalInputError

__all__ = ["QUALITY_COLUMNS", "TET_SUFFIXES", "quality_row", "markdown_table", "collect_quality"]


QUALITY_COLUMNS = ("file", "V", "T", "inverted", "tetAR mean", "tetAR median", "tetAR max",
                   "triAR mean", "triAR max", "dihedral min", "dihedral max", "self-int", "watertight",
                   "manifold", "chamfer")

TET_SUFFIXES = (".vtu", ".msh", ".mesh", ".vtk")


def _get(d: dict, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def quality_row(name: str, r: dict) -> dict:
    """One table row (flat dict keyed by :data:`QUALITY_COLUMNS`) from a quality-report dict."""
    return {"file": name, "V": r.get("vertex_count"), "T": r.get("tet_count"),
            "inverted": r.get("inverted_tets"),
            "tetAR mean": _get(r, "tet_aspect_ratio", "mean"),
            "tetAR median": _get(r, "tet_aspect_ratio", "median"),
            "tetAR max": _get(r, "tet_aspect_ratio", "max"),
            "triAR mean": _get(r, "tri_aspect_ratio", "mean"),
            "triAR max": _get(r, "tri_aspect_ratio", "max"),
            "dihedral min": _get(r, "dihedral_deg", "min"), "dihedral max": _get(r, "dihedral_deg", "max"),
            "self-int": r.get("self_intersections"), "watertight": r.get("watertight"),
            "manifold": r.get("manifold"), "chamfer": r.get("chamfer")}


def _cell(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def markdown_table(rows: list[dict], columns: tuple[str, ...]) -> str:
    """Markdown table of ``rows`` (dicts) with the given column order."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _read_tet_file(path: Path):
    import meshio
    import numpy as np

    from nvmg_warp.mesh import TetMesh

    try:
        m = meshio.read(path)
    except Exception as exc:
        raise EvalInputError(f"{path}: cannot read ({exc})") from None
    tets = [c.data for c in m.cells if c.type == "tetra"]
    if not tets:
        raise EvalInputError(f"{path}: no tetra cells")
    return TetMesh(np.asarray(m.points, np.float64)[:, :3], np.concatenate(tets).astype(np.int32))


def collect_quality(folder: str | Path) -> list[dict]:
    """Quality rows of a folder: its ``*.quality.json`` reports, else its tet mesh files measured.

    A tet mesh with a report beside it (``name.quality.json`` for ``name.vtu``) is not measured again.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise EvalInputError(f"{folder}: not a folder")
    rows = []
    reported = set()
    for p in sorted(folder.glob("*.quality.json")):
        try:
            r = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise EvalInputError(f"{p}: unreadable quality report ({exc})") from None
        if not isinstance(r, dict):
            raise EvalInputError(f"{p}: expected a JSON object")
        stem = p.name[: -len(".quality.json")]
        reported.add(stem)
        rows.append(quality_row(stem, r))
    meshes = [p for p in sorted(folder.iterdir())
              if p.is_file() and p.suffix.lower() in TET_SUFFIXES and p.stem not in reported]
    if meshes:
        from nvmg_warp.quality import quality_report

        for p in meshes:
            rows.append(quality_row(p.name, quality_report(_read_tet_file(p)).to_dict()))
    if not rows:
        raise EvalInputError(f"{folder}: no *.quality.json reports or tet meshes ({', '.join(TET_SUFFIXES)})")
    rows.sort(key=lambda r: r["file"])
    return rows
