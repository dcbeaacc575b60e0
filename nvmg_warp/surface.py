"""Loading and checking triangle surfaces (numpy; trimesh only for what numpy does not read).

OBJ, STL, PLY and OFF files are read with numpy here (the ``mesh`` command's start-up would
otherwise spend about a second importing trimesh, scipy.spatial and networkx); each reader returns
exactly what ``trimesh.load(path, force="mesh", process=False)`` returns for the files it accepts
and hands everything else (GLB/glTF, OBJ with several materials or objects, texture seams, ...) to
trimesh. ``tests/test_surface_io.py`` checks both against each other.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InvalidMeshError
from .mesh import validate_cells, validate_points

#: Surface formats :func:`load_surface` reads (OBJ/STL/PLY/OFF with numpy, GLB/glTF through trimesh).
SURFACE_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


def validate_surface(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices (V,3) float64, faces (F,3) int64)`` or raise :class:`InvalidMeshError`.

    Rejects empty meshes, NaN/inf coordinates, out-of-range indices and meshes whose faces are all
    degenerate (zero area).
    """
    v = validate_points(vertices, name="surface vertices")
    f = validate_cells(faces, len(v), 3, name="surface faces")
    if len(v) == 0 or len(f) == 0:
        raise InvalidMeshError(f"surface is empty ({len(v)} vertices, {len(f)} faces)")
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not (area2 > 0).any():
        raise InvalidMeshError("surface has no face of positive area")
    ext = v[f.ravel()].max(axis=0) - v[f.ravel()].min(axis=0)
    if not ext.max() > 0:
        raise InvalidMeshError("surface has zero extent")
    return v, f


def load_surface(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface (OBJ/STL/PLY/OFF/GLB); all parts of a scene are concatenated.

    OBJ files are checked line by line before they are parsed, because trimesh silently accepts
    malformed face records: index ``0`` (OBJ counts from 1) wraps to the last vertex, and faces of one
    or two vertices are dropped.  Binary STL files are checked against their triangle count.

    Returns:
        ``(vertices, faces)``: vertices [file unit] (V, 3) float64 and faces (F, 3) int64.

    Raises:
        InvalidMeshError: missing, unreadable, corrupt or empty file, or a malformed mesh (index 0 or
            out of range, NaN/inf coordinates, no face of positive area, ...), naming the file and,
            for OBJ, the line.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidMeshError(f"{path}: " + ("not a regular file" if path.exists() else "no such file"))
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InvalidMeshError(f"{path}: unsupported surface format {path.suffix!r} "
                               f"(expected one of {', '.join(SURFACE_SUFFIXES)})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidMeshError(f"{path}: cannot read file ({exc.strerror or exc})") from exc
    if not data.strip():
        raise InvalidMeshError(f"{path}: file is empty")
    try:
        if suffix == ".obj":
            check_obj_text(data)
        elif suffix == ".stl":
            _check_stl(data)
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from None
    arrays = read_surface_arrays(suffix, data)
    if arrays is None:  # not a file the numpy readers take: trimesh (imported only here)
        import trimesh

        try:
            loaded = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
        except Exception as exc:  # trimesh raises many types on corrupt files
            raise InvalidMeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
        arrays = getattr(loaded, "vertices", None), getattr(loaded, "faces", None)
    verts, faces = arrays
    if verts is None or faces is None or len(verts) == 0 or len(faces) == 0:
        raise InvalidMeshError(f"{path}: file holds no triangles")
    try:
        return validate_surface(np.asarray(verts), np.asarray(faces))
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from None


def check_obj_text(data: bytes) -> None:
    """Raise :class:`InvalidMeshError` naming the line of the first malformed ``v`` or ``f`` record.

    Checks what trimesh does not: every face has at least 3 vertices; every vertex reference is a
    non-zero integer (OBJ counts from 1; negative values count back from the last vertex defined so
    far) and refers to an existing vertex; every ``v`` line has 3 finite coordinates.
    """
    text = data.decode("utf-8", errors="replace")
    if "\x00" in text:
        raise InvalidMeshError("not a text OBJ file (NUL bytes)")
    defined = 0
    faces = []  # (line number, positive 1-based indices) checked against the final vertex count
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line[:2] in ("v ", "v\t", "f ", "f\t") and "#" in line:
            # trimesh's parser fails on these with an unhelpful message
            raise InvalidMeshError(f"line {lineno}: comment after the data ({line!r}); OBJ comments need a "
                                   f"line of their own")
        if line.startswith("v ") or line.startswith("v\t"):
            parts = line.split()[1:4]
            try:
                xyz = [float(x) for x in parts]
            except ValueError:
                raise InvalidMeshError(f"line {lineno}: vertex coordinates {' '.join(parts)!r} are not numbers") \
                    from None
            if len(xyz) < 3:
                raise InvalidMeshError(f"line {lineno}: vertex has {len(xyz)} coordinates, needs 3")
            if not all(np.isfinite(xyz)):
                raise InvalidMeshError(f"line {lineno}: vertex coordinates {' '.join(parts)} are not finite")
            defined += 1
        elif line.startswith("f ") or line.startswith("f\t"):
            refs = line.split()[1:]
            if len(refs) < 3:
                raise InvalidMeshError(f"line {lineno}: face has {len(refs)} vertices, needs at least 3")
            for ref in refs:
                token = ref.split("/", 1)[0]
                try:
                    k = int(token)
                except ValueError:
                    raise InvalidMeshError(f"line {lineno}: face vertex {ref!r} is not an integer index") from None
                if k == 0:
                    raise InvalidMeshError(f"line {lineno}: face vertex index 0 (OBJ indices start at 1; "
                                           f"negative ones count back from the last vertex)")
                if k < 0 and -k > defined:
                    raise InvalidMeshError(f"line {lineno}: relative face vertex index {k} reaches before the "
                                           f"first vertex ({defined} defined so far)")
                if k > 0:
                    faces.append((lineno, k))
    for lineno, k in faces:
        if k > defined:
            raise InvalidMeshError(f"line {lineno}: face vertex index {k} is out of range "
                                   f"(the file defines {defined} vertices)")


def _check_stl(data: bytes) -> None:
    # ASCII STL starts with "solid"; binary STL is an 80-byte header, a uint32 triangle count and 50
    # bytes a triangle (some binary exporters also start the header with "solid", so check the size)
    if len(data) >= 84:
        count = int(np.frombuffer(data[80:84], dtype="<u4")[0])
        if len(data) == 84 + 50 * count:
            if count == 0:
                raise InvalidMeshError("binary STL holds 0 triangles")
            return
    if data.lstrip()[:5].lower() == b"solid":
        return
    if len(data) < 84:
        raise InvalidMeshError(f"not an STL file (ASCII STL starts with 'solid'; binary STL has at least "
                               f"84 bytes, this file {len(data)})")
    raise InvalidMeshError(f"corrupt binary STL: the header announces {count} triangles = "
                           f"{84 + 50 * count} bytes, the file has {len(data)}")


# ------------------------------------------------------------------------------------ numpy readers
#
# Each returns (vertices (V,3) float64, faces (F,3) int64) equal to trimesh.load(..., force="mesh",
# process=False, skip_materials=True) for the files it accepts, or None to hand the file to trimesh
# (whose error messages then stay what they were). Malformed numbers etc. are caught before
# (check_obj_text, _check_stl) or by validate_surface after.


def read_surface_arrays(suffix: str, data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """``(vertices (V,3) float64, faces (F,3) int64)`` of a surface file's bytes, or ``None``.

    ``None`` means "not one the numpy readers take": GLB/glTF, and the OBJ/STL/PLY/OFF variants
    whose trimesh reading they do not reproduce (several OBJ objects or materials, texture/normal
    seams that split vertices, line continuations, several ASCII STL solids, PLY with polygons other
    than triangles or extra face properties, ...).
    """
    reader = {".obj": _read_obj, ".stl": _read_stl, ".ply": _read_ply, ".off": _read_off}.get(suffix)
    if reader is None:
        return None
    try:
        return reader(data)
    except (ValueError, IndexError, UnicodeDecodeError):  # anything unusual: trimesh decides
        return None


_OBJ_KEYS = {"v", "vt", "vn", "f", "s", "o", "g", "mtllib", "usemtl"}


def _read_obj(data: bytes):
    text = data.decode("utf-8")
    v_rows: list[list[str]] = []
    polys: list[list[int]] = []
    tails: dict[int, str] = {}  # vertex -> the "/vt/vn" part of its references (seams split vertices)
    names = {"o": set(), "g": set(), "usemtl": set()}
    neg_at = float("inf")  # vertices defined at the first relative (negative) reference
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        key, _, rest = line.partition(" ")
        if key not in _OBJ_KEYS or line.endswith("\\") or "\t" in line:
            return None
        if key == "v":
            v_rows.append(rest.split()[:3])
        elif key == "f":
            refs = rest.split()
            poly = []
            for ref in refs:
                idx, slash, tail = ref.partition("/")
                k = int(idx)
                if k < 0:
                    neg_at = min(neg_at, len(v_rows))
                k = k - 1 if k > 0 else len(v_rows) + k
                if slash:
                    if "-" in tail or tails.setdefault(k, tail) != tail:
                        return None
                poly.append(k)
            polys.append(poly)
        elif key in names:
            names[key].add(rest.strip())
            if len(names[key]) > 1:
                return None
    if not polys or not v_rows or neg_at < len(v_rows):
        # (trimesh counts relative references back from the file's last vertex, OBJ from the last one
        # defined so far: they agree only when no vertex follows them; otherwise trimesh decides)
        return None
    if tails and len(tails) != len({k for p in polys for k in p}):
        return None  # some references carry /vt/vn and some do not: trimesh may split them
    v = np.array(v_rows, dtype=np.float64)
    tris = []
    for p in polys:
        if len(p) == 3:
            tris.append(p)
        elif len(p) == 4:  # trimesh splits a quad along its 0-2 diagonal as (0,1,2), (2,3,0)
            tris.extend(([p[0], p[1], p[2]], [p[2], p[3], p[0]]))
        else:  # larger polygons: a fan from the first vertex
            tris.extend([p[0], p[i], p[i + 1]] for i in range(1, len(p) - 1))
    f = np.array(tris, dtype=np.int64).reshape(-1, 3)
    if v.shape[1:] != (3,) or f.min() < 0 or f.max() >= len(v):
        return None
    # trimesh keeps only the referenced vertices, in file order
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        v, f = v[used], remap[f]
    return v, f


_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("tri", "<f4", (3, 3)), ("attr", "<u2")])


def _read_stl(data: bytes):
    if len(data) >= 84:
        count = int(np.frombuffer(data[80:84], dtype="<u4")[0])
        if len(data) == 84 + 50 * count:  # binary (also when the header starts with "solid")
            tri = np.frombuffer(data, dtype=_STL_DTYPE, count=count, offset=84)["tri"]
            return _soup(tri.astype(np.float64))
    text = data.decode("ascii")
    if text.lower().count("endsolid") > 1 or text.lstrip()[:5].lower() != "solid":
        return None
    rows = []
    facets = 0
    for raw in text.splitlines():
        tok = raw.split()
        if not tok:
            continue
        head = tok[0].lower()
        if head == "vertex":
            if len(tok) != 4:
                return None
            rows.append(tok[1:])
        elif head == "facet":
            facets += 1
    if not rows or len(rows) != 3 * facets:
        return None
    return _soup(np.array(rows, dtype=np.float64).reshape(-1, 3, 3))


def _soup(tri: np.ndarray):
    """The STL result of trimesh: three vertices per triangle, faces 0 1 2, 3 4 5, ... (nothing merged)."""
    n = len(tri)
    return np.ascontiguousarray(tri.reshape(-1, 3)), np.arange(3 * n, dtype=np.int64).reshape(n, 3)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(data: bytes):
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        return None
    nl = data.find(b"\n", end)
    header = data[:end].decode("ascii").splitlines()
    body = data[nl + 1:] if nl >= 0 else b""
    fmt = None
    elements: list[list] = []  # [name, count, [(prop, type) | (prop, count type, index type)]]
    for line in header[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property" and elements:
            if tok[1] == "list":
                elements[-1][2].append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
        else:
            return None
    if [e[0] for e in elements[:2]] != ["vertex", "face"]:
        return None
    (_, nv, vprops), (_, nf, fprops) = elements[:2]
    names = [p[0] for p in vprops]
    if any(len(p) != 2 for p in vprops) or not {"x", "y", "z"} <= set(names) or len(fprops) != 1 \
            or len(fprops[0]) != 3 or fprops[0][0] not in ("vertex_indices", "vertex_index"):
        return None
    cols = [names.index(c) for c in "xyz"]
    if fmt == "ascii":
        lines = body.decode("ascii").split("\n")
        vtok = " ".join(lines[:nv]).split()
        if len(vtok) != nv * len(vprops):
            return None
        table = np.array(vtok, dtype=np.float64).reshape(nv, len(vprops))
        # trimesh stores each column in its declared type (a "float" x is rounded to float32)
        v = np.stack([table[:, c].astype(vprops[c][1]).astype(np.float64) for c in cols], axis=1)
        ftok = np.array(" ".join(lines[nv:nv + nf]).split(), dtype=np.int64)
        if len(ftok) != 4 * nf or (nf and not (ftok[::4] == 3).all()):
            return None
        return np.ascontiguousarray(v), ftok.reshape(nf, 4)[:, 1:].copy()
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        return None
    order = "<" if fmt == "binary_little_endian" else ">"
    vdt = np.dtype([(p[0], order + p[1]) for p in vprops])
    verts = np.frombuffer(body, dtype=vdt, count=nv)
    _, ctype, itype = fprops[0]
    fdt = np.dtype([("n", order + ctype), ("i", order + itype, (3,))])
    faces = np.frombuffer(body, dtype=fdt, count=nf, offset=vdt.itemsize * nv)
    if nf and not (faces["n"] == 3).all():
        return None
    v = np.stack([verts[c].astype(np.float64) for c in "xyz"], axis=1)
    return v, faces["i"].astype(np.int64)


def _read_off(data: bytes):
    lines = [ln.split("#", 1)[0].split() for ln in data.decode("ascii").splitlines()]
    tok = [t for ln in lines for t in ln]
    if not tok or tok[0] != "OFF":
        return None
    nv, nf = int(tok[1]), int(tok[2])
    rows = [ln for ln in lines if ln]
    # the counts may share the OFF line or have their own
    first = 1 if len(rows[0]) > 1 else 2
    vrows = rows[first:first + nv]
    frows = rows[first + nv:first + nv + nf]
    if len(vrows) != nv or len(frows) != nf or any(len(r) != 3 for r in vrows) \
            or any(len(r) != 4 or r[0] != "3" for r in frows):
        return None
    return np.array(vrows, dtype=np.float64), np.array([r[1:] for r in frows], dtype=np.int64)


# ------------------------------------------------------------------------------------ orientation


def orient_consistently(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces re-wound so that each connected part is consistently, outward oriented where possible.

    The winding-number inside test needs consistent winding per part; real meshes (pybullet's data
    among them) sometimes mix orientations. This is ``trimesh.repair.fix_normals(multibody=True)`` in
    numpy (same result, without importing trimesh, scipy and networkx):

    1. faces are connected across edges shared by exactly two of them; in each part, every face is
       wound like its neighbour (a breadth-first walk from the part's first face, which keeps its
       winding);
    2. a part that is then closed (every edge in two of its faces, opposite directions) and has
       negative volume is turned inside out.

    An open part keeps the winding of its first face (trimesh's heuristic; for a part smaller than
    half the mesh trimesh's start face follows set order and may differ). A triangle soup (no shared
    edges, e.g. an STL file as read) is returned unchanged.

    Args:
        vertices: (V, 3) float.
        faces: (F, 3) int.

    Returns:
        (F, 3) int64: the faces, a flipped one as ``(c, b, a)``.
    """
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    n = len(f)
    if n == 0:
        return f
    directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)          # trimesh's faces_to_edges order
    face_of = np.repeat(np.arange(n), 3)
    srt = np.sort(directed, axis=1)
    vmax = int(f.max()) + 1
    key = srt[:, 0] * vmax + srt[:, 1]
    order = np.argsort(key, kind="stable")
    k_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    pair_starts = starts[counts == 2]
    if len(pair_starts) == 0:
        return f
    # the two half-edges of each shared edge, pairs in the order of their sorted vertex pair (as
    # trimesh's group_rows lists them; the walk's start faces depend on it)
    e0, e1 = order[pair_starts], order[pair_starts + 1]
    fa, fb = face_of[e0], face_of[e1]
    keep = fa != fb
    e0, e1, fa, fb = e0[keep], e1[keep], fa[keep], fb[keep]
    if len(fa) == 0:
        return f
    # neighbours wound alike traverse the shared edge in the same direction
    same = directed[e0, 0] == directed[e1, 0]
    a, b = np.minimum(fa, fb), np.maximum(fa, fb)
    flip, comp = _walk_parity(n, a, b, same)
    # 2. closed, consistently wound parts with negative volume are turned inside out
    wound = f.copy()
    wound[flip] = wound[flip, ::-1]
    inverted = np.zeros(n, dtype=bool)
    labels = np.unique(comp[comp >= 0])
    d2 = wound[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    s2 = np.sort(d2, axis=1)
    v = np.asarray(vertices, dtype=np.float64)
    for c in labels:
        idx = np.flatnonzero(comp == c)
        if len(idx) < 4:
            continue
        he = (idx[:, None] * 3 + np.arange(3)).ravel()
        k2 = s2[he, 0] * vmax + s2[he, 1]
        o2 = np.argsort(k2, kind="stable")
        ks = k2[o2]
        st = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        cn = np.diff(np.r_[st, len(ks)])
        if not (cn == 2).all():
            continue  # not closed
        h0, h1 = he[o2[st]], he[o2[st + 1]]
        if not (d2[h0, 0] == d2[h1, 1]).all():
            continue  # not consistently wound (non-orientable)
        if _volume(v[wound[idx]]) < 0.0:
            inverted[idx] = True
    out = f.copy()
    rev = flip ^ inverted
    out[rev] = out[rev, ::-1]
    return out


def _walk_parity(n: int, a: np.ndarray, b: np.ndarray, same: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Breadth-first walk over the face graph: ``(flip (n,) bool, part label (n,) int, -1 if isolated)``.

    Each part starts at its face that comes first in the pair list (networkx's node order in
    trimesh); a face is flipped when its winding disagrees with the face it was reached from.
    """
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    rel = np.concatenate([same, same])
    edge_no = np.concatenate([np.arange(len(a)), np.arange(len(a))])
    o = np.lexsort((edge_no, src))                                  # neighbours in insertion order
    src, dst, rel = src[o], dst[o], rel[o]
    indptr = np.searchsorted(src, np.arange(n + 1))
    comp = np.full(n, -1, dtype=np.int64)
    flip = np.zeros(n, dtype=bool)
    first_seen = np.stack([a, b], axis=1).ravel()
    _, first_idx = np.unique(first_seen, return_index=True)
    for s in first_seen[np.sort(first_idx)]:
        if comp[s] >= 0:
            continue
        comp[s] = s
        frontier = np.array([s])
        while len(frontier):
            lo, hi = indptr[frontier], indptr[frontier + 1]
            cnt = hi - lo
            pos = np.repeat(lo - np.r_[0, np.cumsum(cnt)[:-1]], cnt) + np.arange(cnt.sum())
            nb = dst[pos]
            par = np.repeat(flip[frontier], cnt) ^ rel[pos]
            new = comp[nb] < 0
            nb, par = nb[new], par[new]
            nb_u, first = np.unique(nb, return_index=True)
            first_sorted = np.sort(first)
            nb_u = nb[first_sorted]
            comp[nb_u] = s
            flip[nb_u] = par[first_sorted]
            frontier = nb_u
    return flip, comp


def _volume(tri: np.ndarray) -> float:
    """Signed volume of closed triangles (T,3,3) as trimesh's mass_properties computes it."""
    sample = tri[:: len(tri) // 10 + 1].reshape(-1, 3)
    t = tri - (sample.min(axis=0) + sample.max(axis=0)) / 2.0
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return float((t.sum(axis=1)[:, 0] * cross[:, 0]).sum() / 6.0)


def connected_components(n: int, a, b) -> tuple[int, np.ndarray]:
    """Connected components of an undirected graph in numpy (no scipy import): ``(count, labels (n,))``.

    Nodes ``0..n-1``, edges ``a[i] -- b[i]``. Labels are ``0..count-1`` numbered by each component's
    smallest node (the same partition as ``scipy.sparse.csgraph.connected_components``; the label
    numbers may differ from scipy's). Min-label hooking with pointer jumping: a few passes over the edges.
    """
    a = np.asarray(a, dtype=np.int64).ravel()
    b = np.asarray(b, dtype=np.int64).ravel()
    parent = np.arange(n, dtype=np.int64)
    if n == 0:
        return 0, parent
    while True:
        ra, rb = parent[a], parent[b]
        lo, hi = np.minimum(ra, rb), np.maximum(ra, rb)
        move = lo != hi
        if not move.any():
            break
        np.minimum.at(parent, hi[move], lo[move])
        while True:  # point every node at its root
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
    roots, labels = np.unique(parent, return_inverse=True)
    return int(len(roots)), labels.ravel().astype(np.int64)


#: The 13 neighbour cells "after" a cell (half of the 26), so each pair of cells is visited once.
_FORWARD = [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)]


def close_pairs(points, r: float) -> np.ndarray:
    """All pairs ``i < j`` of points at most ``r`` apart, (k, 2) int64 (``cKDTree.query_pairs`` in numpy).

    A uniform grid of cell ``r``: each point is compared with the points of its own cell and of 13
    of the 26 neighbour cells. Rows are ``(min, max)``; their order is not specified.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    if n < 2 or not r > 0:
        return np.zeros((0, 2), dtype=np.int64)
    cell = np.floor((p - p.min(axis=0)) / r).astype(np.int64) + 1  # one empty layer each side
    dims = cell.max(axis=0) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    ks, ps = key[order], p[order]
    out = []
    for off in [(0, 0, 0)] + _FORWARD:
        nk = ks + (off[0] * dims[1] + off[1]) * dims[2] + off[2]
        lo = np.searchsorted(ks, nk, side="left")
        hi = np.searchsorted(ks, nk, side="right")
        if off == (0, 0, 0):
            lo = np.maximum(lo, np.arange(1, n + 1))  # same cell: each pair once
        cnt = np.maximum(hi - lo, 0)
        total = int(cnt.sum())
        if total == 0:
            continue
        i = np.repeat(np.arange(n), cnt)
        j = np.repeat(lo, cnt) + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        d2 = ((ps[i] - ps[j]) ** 2).sum(axis=1)
        keep = d2 <= r * r
        a, b = order[i[keep]], order[j[keep]]
        out.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1))
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    return np.concatenate(out).astype(np.int64)
