"""MagicaVoxel ``.vox`` files: read and write occupancy grids (with optional colours), exactly.

Layout (MagicaVoxel's published format, version 150; version 200 files, which MagicaVoxel 0.99+
writes, are read too)::

    "VOX " int32 version
    chunk MAIN (content 0 bytes, children = all other chunks)
        [PACK int32 model_count]
        SIZE int32 sx, sy, sz                 one SIZE + XYZI pair per model
        XYZI int32 n, then n x (uint8 x, y, z, colour_index)   colour_index in 1..255
        [RGBA 256 x (uint8 r, g, b, a)]        palette entry k is colour index k + 1
        [nTRN, nGRP, nSHP, MATL, LAYR, rOBJ, rCAM, NOTE, IMAP, ...: scene data, skipped]

Every chunk is ``id (4 ASCII bytes), content size (int32), children size (int32), content, children``;
all integers little-endian. MagicaVoxel is **z up**; the grids of this project are indexed
``[x, y, z]`` with **y up** (the procedural data and the diffusion model). :func:`read_vox` and
:func:`write_vox` convert between the two with the proper rotation used everywhere in the project
(``(x, y, z)_yup -> (x, -z, y)_zup``, see ``cli_generate.Z_UP_TO_Y_UP``) unless ``frame="z-up"``, so a
generated chair saved as ``.vox`` stands upright in MagicaVoxel and reads back as the same array.

Anything malformed raises :class:`~nvmg_warp.errors.InvalidVoxelError` naming the problem.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import write_atomic
from .errors import InvalidVoxelError

#: Version written by :func:`write_vox`; versions read by :func:`read_vox`.
VERSION = 150
READ_VERSIONS = (150, 200)
#: MagicaVoxel stores coordinates as uint8 (and its editor caps a model at 256 per side).
MAX_SIDE = 256
FRAMES = ("y-up", "z-up")
#: Palette written when none is given: index 1 light blue (the project's preview colour), 2 orange,
#: 3 green, 4 red (the editing module colours parts of different sources with 1..4); the rest grey.
DEFAULT_PALETTE = np.full((256, 4), (180, 180, 180, 255), np.uint8)
DEFAULT_PALETTE[:4] = [(140, 173, 230, 255), (240, 150, 60, 255), (110, 190, 110, 255), (220, 80, 80, 255)]


@dataclass
class VoxModel:
    """One model of a ``.vox`` file.

    Attributes:
        colors: Colour index per voxel, shape (rx, ry, rz), uint8; 0 = empty, 1..255 = palette entry.
            Indexed in the frame it was read in (``[x, y, z]``, y up by default).
        palette: RGBA of colour indices 1..256 (row k is index k + 1), shape (256, 4), uint8.
    """

    colors: np.ndarray
    palette: np.ndarray

    @property
    def occupancy(self) -> np.ndarray:
        """Filled voxels, shape of ``colors``, bool."""
        return self.colors > 0


def _to_file_frame(a: np.ndarray, frame: str) -> np.ndarray:
    # y-up [x, y, z] -> z-up [x, y', z'] with y' = -z, z' = y (a rotation, not a mirror)
    return np.ascontiguousarray(np.flip(np.swapaxes(a, 1, 2), axis=1)) if frame == "y-up" else a


def _from_file_frame(a: np.ndarray, frame: str) -> np.ndarray:
    return np.ascontiguousarray(np.swapaxes(np.flip(a, axis=1), 1, 2)) if frame == "y-up" else a


def _check_frame(frame: str) -> None:
    if frame not in FRAMES:
        raise InvalidVoxelError(f"frame must be one of {FRAMES}, got {frame!r}")


def _chunks(data: bytes, start: int, end: int, where: str):
    """Yield ``(id, content, children_start, children_end)`` of the chunks in ``data[start:end]``."""
    pos = start
    while pos < end:
        if end - pos < 12:
            raise InvalidVoxelError(f"truncated chunk header at byte {pos} in {where}")
        cid = data[pos:pos + 4]
        n, m = struct.unpack_from("<ii", data, pos + 4)
        if n < 0 or m < 0 or pos + 12 + n + m > end:
            name = cid.decode("ascii", "replace")
            raise InvalidVoxelError(f"chunk {name!r} at byte {pos} claims {n}+{m} bytes, past the end of {where} "
                                    f"(truncated or corrupt file)")
        yield cid, data[pos + 12:pos + 12 + n], pos + 12 + n, pos + 12 + n + m
        pos += 12 + n + m


def parse_vox(data: bytes, *, frame: str = "y-up") -> list[VoxModel]:
    """Decode the bytes of a ``.vox`` file into its models (see the module docstring for the layout).

    Args:
        data: File contents.
        frame: ``"y-up"`` (default: rotate into the project's ``[x, y, z]`` y-up frame) or ``"z-up"``
            (MagicaVoxel's own axes).

    Returns:
        The models, in file order (at least one).

    Raises:
        InvalidVoxelError: Bad magic or version, truncated or inconsistent chunks, no model, voxels
            outside their model's SIZE, colour index 0, a malformed palette.
    """
    _check_frame(frame)
    if len(data) < 8 or data[:4] != b"VOX ":
        raise InvalidVoxelError("not a MagicaVoxel file (missing 'VOX ' magic)")
    (version,) = struct.unpack_from("<i", data, 4)
    if version not in READ_VERSIONS:
        raise InvalidVoxelError(f"unsupported .vox version {version} (reads {READ_VERSIONS})")
    if len(data) < 20 or data[8:12] != b"MAIN":
        raise InvalidVoxelError("no MAIN chunk after the header")
    n, m = struct.unpack_from("<ii", data, 12)
    if n < 0 or m < 0 or 20 + n + m > len(data):
        raise InvalidVoxelError(f"MAIN chunk claims {n}+{m} bytes, the file holds {len(data) - 20} after its "
                                "header (truncated or corrupt file)")
    if 20 + n + m < len(data):
        raise InvalidVoxelError(f"{len(data) - 20 - n - m} bytes after the MAIN chunk (corrupt file)")
    c0, c1 = 20 + n, 20 + n + m
    sizes: list[tuple[int, int, int]] = []
    models: list[np.ndarray] = []
    palette = DEFAULT_PALETTE.copy()
    pack = None
    for cid, content, _, _ in _chunks(data, c0, c1, "MAIN"):
        if cid == b"PACK":
            if len(content) != 4:
                raise InvalidVoxelError(f"PACK chunk holds {len(content)} bytes, expected 4")
            (pack,) = struct.unpack("<i", content)
        elif cid == b"SIZE":
            if len(content) != 12:
                raise InvalidVoxelError(f"SIZE chunk holds {len(content)} bytes, expected 12")
            if len(sizes) != len(models):
                raise InvalidVoxelError(f"SIZE chunk {len(sizes)} is not followed by an XYZI chunk")
            size = struct.unpack("<iii", content)
            if min(size) < 1 or max(size) > MAX_SIDE:
                raise InvalidVoxelError(f"model size {size} outside 1..{MAX_SIDE}")
            sizes.append(size)
        elif cid == b"XYZI":
            if len(sizes) != len(models) + 1:
                raise InvalidVoxelError("XYZI chunk without a SIZE chunk before it")
            if len(content) < 4:
                raise InvalidVoxelError("XYZI chunk too short for its voxel count")
            (count,) = struct.unpack_from("<i", content, 0)
            if count < 0 or len(content) != 4 + 4 * count:
                raise InvalidVoxelError(f"XYZI chunk says {count} voxels but holds {len(content) - 4} bytes "
                                        f"({(len(content) - 4) // 4} voxels)")
            xyzi = np.frombuffer(content, np.uint8, offset=4).reshape(count, 4)
            sx, sy, sz = sizes[-1]
            bad = (xyzi[:, 0] >= sx) | (xyzi[:, 1] >= sy) | (xyzi[:, 2] >= sz)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise InvalidVoxelError(f"voxel {tuple(int(v) for v in xyzi[k, :3])} of model {len(models)} lies "
                                        f"outside its size {sizes[-1]}")
            if (xyzi[:, 3] == 0).any():
                raise InvalidVoxelError(f"model {len(models)} has voxels with colour index 0 (reserved for empty)")
            grid = np.zeros((sx, sy, sz), np.uint8)
            grid[xyzi[:, 0], xyzi[:, 1], xyzi[:, 2]] = xyzi[:, 3]
            models.append(grid)
        elif cid == b"RGBA":
            if len(content) != 1024:
                raise InvalidVoxelError(f"RGBA chunk holds {len(content)} bytes, expected 1024")
            palette = np.frombuffer(content, np.uint8).reshape(256, 4).copy()
        # other chunks (scene graph, materials, layers, cameras, notes) carry no geometry
    if len(sizes) != len(models):
        raise InvalidVoxelError(f"SIZE chunk {len(sizes) - 1} has no XYZI chunk")
    if not models:
        raise InvalidVoxelError("the file holds no model (no SIZE/XYZI chunks)")
    if pack is not None and pack != len(models):
        raise InvalidVoxelError(f"PACK says {pack} models, the file holds {len(models)}")
    return [VoxModel(_from_file_frame(g, frame), palette) for g in models]


def encode_vox(colors: np.ndarray, *, palette: np.ndarray | None = None, frame: str = "y-up") -> bytes:
    """Encode one model as the bytes of a version-150 ``.vox`` file (MAIN, SIZE, XYZI, RGBA).

    Args:
        colors: Occupancy (bool) or colour indices (integers 0..255, 0 = empty), shape (rx, ry, rz),
            every side 1..256, in ``frame``.
        palette: RGBA of indices 1..256, shape (256, 4), uint8; default :data:`DEFAULT_PALETTE`.
        frame: ``"y-up"`` (default) or ``"z-up"`` (see :func:`parse_vox`).

    Raises:
        InvalidVoxelError: Not 3-D, a side outside 1..256, indices outside 0..255, a bad palette.
    """
    _check_frame(frame)
    a = np.asarray(colors)
    if a.ndim != 3:
        raise InvalidVoxelError(f"expected a 3-D grid, got shape {a.shape}")
    if min(a.shape) < 1 or max(a.shape) > MAX_SIDE:
        raise InvalidVoxelError(f".vox models are 1..{MAX_SIDE} voxels a side, got {a.shape}")
    if a.dtype == bool:
        a = a.astype(np.uint8)
    elif np.issubdtype(a.dtype, np.integer):
        if a.min() < 0 or a.max() > 255:
            raise InvalidVoxelError(f"colour indices must be in 0..255, got {a.min()}..{a.max()}")
        a = a.astype(np.uint8)
    else:
        raise InvalidVoxelError(f"expected bool occupancy or integer colour indices, got {a.dtype}")
    pal = DEFAULT_PALETTE if palette is None else np.asarray(palette)
    if pal.shape != (256, 4):
        raise InvalidVoxelError(f"palette must have shape (256, 4), got {pal.shape}")
    a = _to_file_frame(a, frame)
    idx = np.argwhere(a > 0)
    xyzi = np.concatenate([idx.astype(np.uint8), a[tuple(idx.T)][:, None]], axis=1)

    def chunk(cid: bytes, content: bytes, children: bytes = b"") -> bytes:
        return cid + struct.pack("<ii", len(content), len(children)) + content + children

    body = (chunk(b"SIZE", struct.pack("<iii", *a.shape))
            + chunk(b"XYZI", struct.pack("<i", len(xyzi)) + xyzi.tobytes())
            + chunk(b"RGBA", pal.astype(np.uint8).tobytes()))
    return b"VOX " + struct.pack("<i", VERSION) + chunk(b"MAIN", b"", body)


def read_vox(path: str | os.PathLike, *, frame: str = "y-up") -> list[VoxModel]:
    """Read every model of a ``.vox`` file (see :func:`parse_vox`); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise InvalidVoxelError(f"{path}: no such file")
    try:
        return parse_vox(path.read_bytes(), frame=frame)
    except InvalidVoxelError as exc:
        raise InvalidVoxelError(f"{path}: {exc}") from None
    except OSError as exc:
        raise InvalidVoxelError(f"{path}: cannot read ({exc})") from exc


def write_vox(path: str | os.PathLike, colors: np.ndarray, *, palette: np.ndarray | None = None,
              frame: str = "y-up") -> Path:
    """Write one model to ``path`` atomically (see :func:`encode_vox`). Returns ``Path(path)``."""
    data = encode_vox(colors, palette=palette, frame=frame)
    return write_atomic(path, lambda p: p.write_bytes(data))
