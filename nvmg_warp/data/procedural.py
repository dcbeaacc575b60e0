"""Procedural shape families with ShapeNet-like variety: chair, table, lamp, bench, airplane.

Each family is a parametric generator: overall proportions are drawn first, then a style per part
(legs, seat, back, arms, stretchers, bases, shades, wings, tails, engines, ...) with random sizes and
optional parts, including slats, frames and cut-outs (holes, non-zero genus) and, occasionally, thin
parts. Parts overlap on purpose and are merged with an exact ``manifold3d`` boolean union, so every
shape is **one watertight solid** (checked; a draw that falls apart is redrawn deterministically).

Shapes are reproducible: ``generate_shape(category, seed)`` depends only on its arguments (numpy
``SeedSequence([seed, category_id, attempt])``), and the continuous parameters make the number of
distinct shapes per class unbounded. Output meshes are normalised so that their bounding box is
centred in the unit cube [0,1]^3 with longest side 1; the frame is y-up, front towards +z (airplanes:
nose towards +z).

Part thickness is at least ``MIN_PART`` (a fraction of the longest side, 0.042 > 1/32), so that a
32^3 voxelization keeps every part; with probability ``THIN_PROB`` a shape uses thin parts
(``THIN_PART``) for some of its members, as real collections do.

Example:
    >>> from nvmg_warp.data.procedural import generate_shape
    >>> mesh = generate_shape("chair", 3)
    >>> bool(mesh.is_watertight), float(mesh.extents.max().round(6))
    (True, 1.0)
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from nvmg_warp.errors import NvmgError

from ._geom import (
    Manifold,
    box,
    component_count,
    cylinder,
    ellipse,
    ellipsoid,
    hull,
    normalize_to_unit_cube,
    prism,
    rot_x,
    rotated_box,
    rounded_rect,
    sphere,
    subtract,
    to_trimesh,
    torus,
    union,
)

#: Fixed ids used in the seed sequence (never reorder: changing them changes every shape).
CATEGORY_IDS: dict[str, int] = {"chair": 1, "table": 2, "lamp": 3, "bench": 4, "airplane": 5}
CATEGORIES: tuple[str, ...] = tuple(CATEGORY_IDS)

#: Minimum part thickness as a fraction of the shape's longest side (1/32 = 0.031 plus margin).
MIN_PART = 0.042
#: Thickness fraction used by "thin" shapes (kept by a 64^3 grid, may vanish at 32^3).
THIN_PART = 0.02
#: Probability that a shape is drawn in thin mode.
THIN_PROB = 0.1
#: Redraws allowed when a draw is not a single connected solid.
MAX_ATTEMPTS = 6


class _Ctx:
    """Random source plus the thickness scale of one shape draw."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.size = 1.0  # expected longest side (model units), set by each family
        self.thin = bool(rng.random() < THIN_PROB)
        self.style: dict[str, object] = {}

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def p(self, prob: float) -> bool:
        return bool(self.rng.random() < prob)

    def pick(self, name: str, options: list[str], weights: list[float] | None = None) -> str:
        w = None if weights is None else np.asarray(weights, dtype=float) / np.sum(weights)
        choice = str(options[int(self.rng.choice(len(options), p=w))])
        self.style[name] = choice
        return choice

    def th(self, lo: float, hi: float, *, thinnable: bool = True) -> float:
        """Thickness in model units: fraction in [lo, hi] of ``size``, never below the minimum."""
        floor = THIN_PART if (self.thin and thinnable) else MIN_PART
        lo_f = max(lo, floor) if not (self.thin and thinnable) else floor
        hi_f = max(hi, lo_f) if not (self.thin and thinnable) else max(floor * 1.4, lo_f)
        return self.size * self.u(lo_f, hi_f)


def _leg(c: _Ctx, top: np.ndarray, bottom: np.ndarray, t: float, profile: str, overlap: float) -> Manifold:
    """A leg from ``bottom`` up into ``top`` (extended by ``overlap`` at the top end)."""
    if profile == "round":
        taper = c.u(0.6, 1.0)
        direction = (top - bottom) / np.linalg.norm(top - bottom)
        return cylinder(bottom, top + overlap * direction, 0.5 * t * taper, 0.5 * t)
    if profile == "square":
        if np.allclose(top[[0, 2]], bottom[[0, 2]]):
            h = top[1] - bottom[1] + overlap
            return box((bottom[0], bottom[1] + 0.5 * h, bottom[2]), (t, h, t))
        return _slanted_bar(bottom, top, t, t, overlap)
    raise ValueError(profile)


def _slanted_bar(p0: np.ndarray, p1: np.ndarray, tx: float, tz: float, overlap: float = 0.0) -> Manifold:
    """Square-section bar from ``p0`` to ``p1`` (extended by ``overlap`` at both ends)."""
    d = p1 - p0
    length = float(np.linalg.norm(d))
    y = d / length
    x = np.cross(y, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(y, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    rot = np.stack([x, y, z], axis=1)
    return rotated_box(0.5 * (p0 + p1), (tx, length + 2 * overlap, tz), rot)


def _bar(p0, p1, t: float, profile: str = "square") -> Manifold:
    """Stretcher / rail between two points, slightly extended into what it joins."""
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    if profile == "round":
        return cylinder(p0, p1, 0.5 * t, extend=0.3 * t)
    return _slanted_bar(p0, p1, t, t, overlap=0.3 * t)


def _slab(outline: str, width: float, depth: float, thickness: float, y0: float, c: _Ctx) -> Manifold:
    """Horizontal slab (seat / top / shelf) spanning ``y in [y0, y0 + thickness]``."""
    if outline == "box":
        return box((0.0, y0 + 0.5 * thickness, 0.0), (width, thickness, depth))
    if outline == "rounded":
        poly = rounded_rect(width, depth, c.u(0.1, 0.45) * min(width, depth))
    elif outline in ("round", "oval"):
        poly = ellipse(width, depth)
    else:
        raise ValueError(outline)
    return prism(poly, thickness, axis="y", offset=y0)


def _holes_in_panel(
    c: _Ctx, width: float, height: float, depth_axis: str, center, count: int
) -> list[Manifold]:
    """Cutters (rectangles, circles or slots) through a panel of ``width`` x ``height`` at ``center``.

    The panel's thin direction is ``depth_axis`` ("x" or "z"); its height runs along y.
    """
    cx, cy, cz = center
    cutters = []
    kind = c.pick("hole_shape", ["rect", "circle", "slot"])
    span = 3.0 * c.size
    for i in range(count):
        fy = (i + 1) / (count + 1)
        hw = width * c.u(0.35, 0.7) / (1 if count == 1 else 1.2)
        hh = height * c.u(0.25, 0.55) / count
        y = cy - 0.5 * height + fy * height
        if kind == "circle":
            r = 0.5 * min(hw, hh * 1.6)
            if depth_axis == "z":
                cutters.append(cylinder((cx, y, cz - span), (cx, y, cz + span), r))
            else:
                cutters.append(cylinder((cx - span, y, cz), (cx + span, y, cz), r))
        else:
            if kind == "slot":
                hh = min(hh, 0.3 * hw)
            size = (hw, hh, 2 * span) if depth_axis == "z" else (2 * span, hh, hw)
            cutters.append(box((cx, y, cz), size))
    return cutters


# ----------------------------------------------------------------------------------------------- chair


def _legs4(c: _Ctx, width: float, depth: float, y_top: float, style: str, overlap: float):
    """Four legs under a rectangle of ``width`` x ``depth`` whose underside is at ``y_top``.

    Returns (parts, leg top points (4, 3), leg bottom points (4, 3), leg thickness).
    """
    t = c.th(0.045, 0.085)
    profile = c.pick("leg_profile", ["square", "round"])
    inset = c.u(0.0, 0.12)
    xs = 0.5 * width * (1 - inset) - 0.5 * t
    zs = 0.5 * depth * (1 - inset) - 0.5 * t
    splay = c.u(0.04, 0.12) * c.size if style == "splayed4" else 0.0
    tops, bottoms, parts = [], [], []
    for sx in (-1, 1):
        for sz in (-1, 1):
            top = np.array([sx * xs, y_top, sz * zs])
            bottom = np.array([sx * (xs + splay), 0.0, sz * (zs + splay)])
            parts.append(_leg(c, top, bottom, t, profile, overlap))
            tops.append(top)
            bottoms.append(bottom)
    return parts, np.array(tops), np.array(bottoms), t


def _stretchers(c: _Ctx, tops: np.ndarray, bottoms: np.ndarray, t: float) -> list[Manifold]:
    """Stretchers between four legs at a random height: H-frame, box ring or cross."""
    kind = c.pick("stretcher", ["h", "ring", "side", "cross"])
    f = c.u(0.15, 0.4)
    pts = bottoms + f * (tops - bottoms)  # order: (-,-), (-,+), (+,-), (+,+)
    st = max(0.7 * t, MIN_PART * c.size) if not c.thin else t
    parts = []
    if kind in ("h", "side", "ring"):
        parts += [_bar(pts[0], pts[1], st), _bar(pts[2], pts[3], st)]
    if kind == "h":
        parts.append(_bar(0.5 * (pts[0] + pts[1]), 0.5 * (pts[2] + pts[3]), st))
    if kind == "ring":
        parts += [_bar(pts[0], pts[2], st), _bar(pts[1], pts[3], st)]
    if kind == "cross":
        parts += [_bar(pts[0], pts[3], st), _bar(pts[1], pts[2], st)]
    return parts


def _pedestal(c: _Ctx, y_top: float, reach: float) -> list[Manifold]:
    """Central column with a star, disk or cross base reaching ``reach`` from the axis."""
    r = 0.5 * c.th(0.06, 0.12)
    base = c.pick("pedestal_base", ["star", "disk", "cross"], [0.5, 0.3, 0.2])
    foot_t = c.th(0.045, 0.07)
    parts = []
    if base == "disk":
        parts.append(cylinder((0, 0, 0), (0, foot_t, 0), reach * c.u(0.6, 0.95), segments=28))
        y0 = foot_t
    else:
        n = 4 if base == "cross" else int(c.rng.integers(4, 6))
        y0 = foot_t * c.u(1.0, 2.5) if base == "star" else 0.5 * foot_t
        casters = base == "star" and c.p(0.5)
        for k in range(n):
            a = 2 * np.pi * k / n + (np.pi / 4 if base == "cross" else 0.0)
            end = np.array(
                [reach * np.cos(a), y0 - 0.5 * foot_t if casters else 0.5 * foot_t, reach * np.sin(a)]
            )
            parts.append(cylinder((0, y0, 0), end, 0.5 * foot_t, extend=0.3 * foot_t))
            if casters:
                parts.append(sphere(end - np.array([0, 0.3 * foot_t, 0]), 0.8 * foot_t))
        if casters:
            parts = [p.translate((0.0, foot_t * 0.8, 0.0)) for p in parts]
            y0 += foot_t * 0.8
    parts.append(cylinder((0, 0.5 * y0, 0), (0, y_top + 0.5 * foot_t, 0), r))
    if c.p(0.4):  # a wider plate under the seat
        parts.append(cylinder((0, y_top - foot_t, 0), (0, y_top + 0.2 * foot_t, 0), r * c.u(1.8, 3.0)))
    return parts


def _back(c: _Ctx, width: float, height: float, y0: float, z0: float, seat_t: float) -> list[Manifold]:
    """Chair/bench back from the seat top ``y0`` up ``height``, rear face at ``z0``, tilted backwards."""
    style = c.pick("back", ["solid", "holes", "slat_v", "slat_h", "frame", "spindle"], [3, 2, 2, 2, 1, 1])
    bt = c.th(0.045, 0.08)
    wb = width * c.u(0.75, 1.0)
    down = 0.8 * seat_t  # the back reaches down into the seat
    h = height + down
    cy = 0.5 * h - down
    parts: list[Manifold] = []
    if style in ("solid", "holes"):
        outline = c.pick("back_outline", ["box", "rounded", "arched"])
        if outline == "box":
            panel = box((0, cy, 0), (wb, h, bt))
        else:
            r = c.u(0.15, 0.5) * min(wb, h) if outline == "rounded" else 0.499 * min(wb, h)
            poly = rounded_rect(wb, h, r)
            panel = prism(poly, bt, axis="z", offset=-0.5 * bt).translate((0, cy, 0))
            if outline == "arched":  # flat bottom, round top
                panel = union([panel, box((0, cy - 0.25 * h, 0), (wb, 0.5 * h, bt))])
        if style == "holes":
            cutters = _holes_in_panel(
                c, wb, 0.7 * height, "z", (0, 0.55 * height, 0), int(c.rng.integers(1, 4))
            )
            panel = subtract(panel, cutters)
        parts.append(panel)
    else:
        pt = max(bt, c.th(0.05, 0.08))
        profile = c.pick("back_profile", ["square", "round"])
        for sx in (-1, 1):
            parts.append(box((sx * (0.5 * wb - 0.5 * pt), cy, 0), (pt, h, bt if profile == "square" else pt)))
        rail_h = c.th(0.05, 0.12)
        parts.append(box((0, height - 0.5 * rail_h, 0), (wb, rail_h, bt)))
        inner_w = wb - 2 * pt
        lo = 0.0 if style != "frame" else 0.0
        if style == "slat_v":
            n = int(c.rng.integers(2, 7))
            st = min(c.th(0.045, 0.09), 0.8 * inner_w / n)
            low_rail = c.p(0.5)
            y_lo = height * c.u(0.1, 0.3) if low_rail else lo
            if low_rail:
                parts.append(box((0, y_lo, 0), (wb, rail_h * 0.8, bt)))
            for k in range(n):
                x = -0.5 * inner_w + (k + 0.5) * inner_w / n
                parts.append(box((x, 0.5 * (y_lo + height), 0), (st, height - y_lo, 0.8 * bt)))
        elif style == "slat_h":
            n = int(c.rng.integers(1, 5))
            for k in range(n):
                y = height * (0.15 + 0.6 * k / max(n, 1))
                parts.append(box((0, y, 0), (wb, c.th(0.045, 0.1), 0.8 * bt)))
        elif style == "spindle":
            n = int(c.rng.integers(3, 9))
            r = 0.5 * c.th(0.042, 0.06)
            for k in range(n):
                x = -0.5 * inner_w + (k + 0.5) * inner_w / n
                parts.append(
                    cylinder((x, -0.5 * seat_t, 0), (x, height - 0.5 * rail_h, 0), r, extend=0.2 * rail_h)
                )
    tilt = np.radians(c.u(0.0, 18.0))
    rot = rot_x(-tilt)
    moved = []
    for prt in parts:
        # rotate about the seat's rear edge, then place the rear face at z0
        m = prt.transform(np.hstack([rot, np.zeros((3, 1))]))
        moved.append(m.translate((0.0, y0, z0 + 0.5 * bt)))
    return moved


def _arms(c: _Ctx, width: float, depth: float, y_seat: float, z_back: float) -> list[Manifold]:
    """Armrests: a bar on a front post per side, or solid side panels."""
    style = c.pick("arms", ["bar", "panel", "loop"])
    ah = c.u(0.15, 0.28) * c.size
    at = c.th(0.045, 0.08)
    z_front = 0.5 * depth * c.u(0.5, 1.05)
    parts = []
    for sx in (-1, 1):
        x = sx * (0.5 * width - 0.5 * at)
        z_lo = z_back + 0.02 * c.size
        if style == "panel":
            panel = box(
                (x, y_seat + 0.5 * ah, 0.5 * (z_lo + z_front)), (at, ah + 0.05 * c.size, z_front - z_lo)
            )
            if c.p(0.4):
                panel = subtract(
                    panel,
                    [
                        box(
                            (x, y_seat + 0.5 * ah, 0.5 * (z_lo + z_front)),
                            (3 * at, 0.5 * ah, 0.6 * (z_front - z_lo)),
                        )
                    ],
                )
            parts.append(panel)
        else:
            parts.append(
                box((x, y_seat + ah, 0.5 * (z_lo + z_front)), (at * c.u(1.0, 1.6), at, z_front - z_lo))
            )
            parts.append(box((x, y_seat + 0.5 * ah, z_front - 0.5 * at), (at, ah + at, at)))
            if style == "loop":
                parts.append(box((x, y_seat + 0.5 * ah, z_lo + 0.5 * at), (at, ah + at, at)))
    return parts


def _chair(c: _Ctx) -> Manifold:
    stool = c.p(0.08)
    width = c.u(0.42, 0.72)
    depth = c.u(0.4, 0.65)
    y_seat = c.u(0.38, 0.56)
    back_h = 0.0 if stool else c.u(0.3, 0.65)
    c.size = max(width, depth, y_seat + back_h)
    seat_t = c.th(0.045, 0.1, thinnable=False)
    if c.p(0.15):
        seat_t = c.th(0.08, 0.15, thinnable=False)  # cushion
    outline = c.pick("seat", ["box", "rounded", "round"], [4, 3, 1 if not stool else 4])
    y_under = y_seat - seat_t
    parts = [_slab(outline, width, depth, seat_t, y_under, c)]
    legs = c.pick("legs", ["straight4", "splayed4", "pedestal", "sled", "panel"], [5, 2, 2, 1, 1])
    overlap = 0.5 * seat_t
    if legs in ("straight4", "splayed4"):
        w_legs = width if outline != "round" else 0.72 * width
        d_legs = depth if outline != "round" else 0.72 * depth
        leg_parts, tops, bottoms, t = _legs4(c, w_legs, d_legs, y_under, legs, overlap)
        parts += leg_parts
        if c.p(0.45):
            parts += _stretchers(c, tops, bottoms, t)
    elif legs == "pedestal":
        parts += _pedestal(c, y_under, 0.5 * max(width, depth) * c.u(0.8, 1.1))
    elif legs == "sled":
        t = c.th(0.045, 0.07)
        for sx in (-1, 1):
            x = sx * 0.5 * width * c.u(0.75, 0.95)
            zf, zb = 0.5 * depth * c.u(0.7, 1.0), -0.5 * depth * c.u(0.7, 1.0)
            zf0, zb0 = zf * c.u(1.0, 1.25), zb * c.u(1.0, 1.25)
            parts += [
                _bar((x, 0.5 * t, zb0), (x, 0.5 * t, zf0), t, "round"),
                _bar((x, 0.5 * t, zf0), (x, y_under + overlap, zf), t, "round"),
                _bar((x, 0.5 * t, zb0), (x, y_under + overlap, zb), t, "round"),
            ]
    else:  # side panels
        t = c.th(0.045, 0.08)
        for sx in (-1, 1):
            x = sx * (0.5 * width - 0.5 * t)
            panel = box((x, 0.5 * (y_under + overlap), 0), (t, y_under + overlap, depth * c.u(0.8, 1.0)))
            if c.p(0.6):
                panel = subtract(
                    panel, _holes_in_panel(c, depth * 0.6, y_under * 0.9, "x", (x, 0.5 * y_under, 0), 1)
                )
            parts.append(panel)
    z_back = -0.5 * depth
    if not stool:
        parts += _back(c, width, back_h, y_seat, z_back, seat_t)
        if c.p(0.3):
            parts += _arms(c, width, depth, y_seat, z_back)
    return union(parts)


# ----------------------------------------------------------------------------------------------- table


def _table(c: _Ctx) -> Manifold:
    round_top = c.p(0.25)
    width = c.u(0.6, 1.6)
    depth = width * (1.0 if round_top and c.p(0.6) else c.u(0.4, 1.0))
    height = c.u(0.35, 0.8)
    c.size = max(width, depth, height)
    top_t = c.th(0.04, 0.08, thinnable=False)
    outline = c.pick("top", ["round", "oval"] if round_top else ["box", "rounded"])
    y_under = height - top_t
    parts = [_slab(outline, width, depth, top_t, y_under, c)]
    overlap = 0.5 * top_t
    styles = ["straight4", "splayed4", "pedestal", "trestle", "panel", "tripod"]
    weights = [5, 2, 2, 1, 2, 0] if not round_top else [2, 1, 4, 0, 0, 2]
    legs = c.pick("legs", styles, weights)
    shrink = 0.7 if round_top else 1.0
    if legs in ("straight4", "splayed4"):
        leg_parts, tops, bottoms, t = _legs4(c, shrink * width, shrink * depth, y_under, legs, overlap)
        parts += leg_parts
        if c.p(0.4):  # apron
            ah = c.th(0.05, 0.12)
            at = c.th(0.042, 0.05)
            xs, zs = np.abs(tops[0, 0]), np.abs(tops[0, 2])
            y = y_under - 0.5 * ah + 0.25 * overlap
            parts += [box((0, y, sz * zs), (2 * xs, ah, at)) for sz in (-1, 1)]
            parts += [box((sx * xs, y, 0), (at, ah, 2 * zs)) for sx in (-1, 1)]
        if legs == "straight4" and c.p(0.25):  # lower shelf
            xs, zs = np.abs(tops[0, 0]), np.abs(tops[0, 2])
            parts.append(box((0, height * c.u(0.12, 0.3), 0), (2 * xs + t, c.th(0.042, 0.06), 2 * zs + t)))
        elif c.p(0.35):
            parts += _stretchers(c, tops, bottoms, t)
    elif legs == "pedestal":
        parts += _pedestal(c, y_under, 0.5 * min(width, depth) * c.u(0.6, 0.95))
    elif legs == "tripod":
        t = c.th(0.045, 0.08)
        r_top, r_bot = 0.5 * min(width, depth) * c.u(0.3, 0.6), 0.5 * min(width, depth) * c.u(0.6, 0.9)
        for k in range(3):
            a = 2 * np.pi * k / 3
            top = np.array([r_top * np.cos(a), y_under, r_top * np.sin(a)])
            bottom = np.array([r_bot * np.cos(a), 0.0, r_bot * np.sin(a)])
            parts.append(_leg(c, top, bottom, t, "round", overlap))
        if c.p(0.5):
            parts.append(
                torus(
                    (0, height * c.u(0.2, 0.4), 0),
                    0.5 * (r_top + r_bot) * 0.95,
                    0.5 * t,
                    rot=rot_x(np.pi / 2),
                )
            )
    elif legs == "trestle":
        t = c.th(0.05, 0.09)
        foot = c.th(0.05, 0.08)
        for sx in (-1, 1):
            x = sx * 0.5 * width * c.u(0.7, 0.88)
            parts.append(box((x, 0.5 * (y_under + overlap), 0), (t, y_under + overlap, t * c.u(1.0, 3.0))))
            parts.append(box((x, 0.5 * foot, 0), (t * 1.2, foot, depth * c.u(0.7, 0.95))))
            parts.append(box((x, y_under - 0.5 * foot + overlap, 0), (t * 1.2, foot, depth * c.u(0.6, 0.9))))
        parts.append(
            box((0, y_under * c.u(0.3, 0.6), 0), (width * 0.8, c.th(0.045, 0.08), c.th(0.045, 0.08)))
        )
    else:  # panel sides (desk)
        t = c.th(0.045, 0.09)
        for sx in (-1, 1):
            x = sx * (0.5 * width * c.u(0.85, 1.0) - 0.5 * t)
            panel = box((x, 0.5 * (y_under + overlap), 0), (t, y_under + overlap, depth * c.u(0.8, 1.0)))
            if c.p(0.4):
                panel = subtract(
                    panel, _holes_in_panel(c, depth * 0.6, y_under * 0.8, "x", (x, 0.5 * y_under, 0), 1)
                )
            parts.append(panel)
        if c.p(0.5):  # modesty panel at the back
            parts.append(box((0, y_under * 0.7, -0.5 * depth * 0.8), (width * 0.9, y_under * 0.5, t)))
        if c.p(0.3):  # drawer block
            dw = width * c.u(0.25, 0.4)
            dh = y_under * c.u(0.3, 0.9)
            xs = c.pick("drawer_side", ["left", "right"])
            x = (0.5 * width - 0.5 * dw - t) * (1 if xs == "right" else -1)
            parts.append(box((x, y_under - 0.5 * dh + overlap, 0), (dw, dh + overlap, depth * 0.8)))
    return union(parts)


# ----------------------------------------------------------------------------------------------- bench


def _bench(c: _Ctx) -> Manifold:
    width = c.u(0.9, 2.0)
    depth = c.u(0.28, 0.55)
    y_seat = c.u(0.35, 0.5)
    has_back = c.p(0.45)
    back_h = c.u(0.25, 0.45) if has_back else 0.0
    c.size = max(width, depth, y_seat + back_h)
    seat_t = c.th(0.042, 0.08, thinnable=False)
    y_under = y_seat - seat_t
    seat = c.pick("seat", ["solid", "slats"], [3, 2])
    parts: list[Manifold] = []
    if seat == "solid":
        parts.append(_slab(c.pick("seat_outline", ["box", "rounded"]), width, depth, seat_t, y_under, c))
    else:
        n = int(c.rng.integers(3, 7))
        gap = c.u(0.15, 0.5) * depth / n
        sd = (depth - (n - 1) * gap) / n
        for k in range(n):
            z = -0.5 * depth + 0.5 * sd + k * (sd + gap)
            parts.append(box((0, y_seat - 0.5 * seat_t, z), (width, seat_t, sd)))
        bt = c.th(0.045, 0.07)
        nb = int(c.rng.integers(2, 4))
        for k in range(nb):
            x = -0.5 * width * 0.85 + k * width * 0.85 / (nb - 1)
            parts.append(box((x, y_under - 0.5 * bt + 0.3 * seat_t, 0), (bt, bt, depth * 0.95)))
        y_under = y_under - bt + 0.3 * seat_t
    overlap = 0.5 * seat_t
    legs = c.pick("legs", ["legs4", "legs6", "panel", "aframe", "loop"], [3, 1, 2, 1, 1])
    if legs in ("legs4", "legs6"):
        leg_parts, tops, bottoms, t = _legs4(c, width * c.u(0.8, 1.0), depth, y_under, "straight4", overlap)
        parts += leg_parts
        if legs == "legs6":
            parts += [
                _leg(
                    c,
                    np.array([0.0, y_under, tops[k, 2]]),
                    np.array([0.0, 0.0, tops[k, 2]]),
                    t,
                    "square",
                    overlap,
                )
                for k in (0, 1)
            ]
        if c.p(0.5):
            parts += _stretchers(c, tops, bottoms, t)
    else:
        t = c.th(0.045, 0.09)
        for sx in (-1, 1):
            x = sx * (0.5 * width * c.u(0.75, 0.98) - 0.5 * t)
            if legs == "panel":
                panel = box((x, 0.5 * (y_under + overlap), 0), (t, y_under + overlap, depth * c.u(0.8, 1.0)))
                if c.p(0.5):
                    r = 0.35 * min(depth, y_under)
                    panel = subtract(
                        panel,
                        [cylinder((x - 1, 0, 0), (x + 1, 0, 0), r), box((x, 0.5 * r, 0), (3 * t, r, 2 * r))],
                    )
                parts.append(panel)
            elif legs == "aframe":
                zb = 0.5 * depth * c.u(0.8, 1.1)
                for sz in (-1, 1):
                    parts.append(
                        _slanted_bar(
                            np.array([x, 0.0, sz * zb]), np.array([x, y_under + overlap, 0.0]), t, t, 0.0
                        )
                    )
                parts.append(box((x, 0.5 * t, 0), (t, t, 2 * zb)))
            else:  # closed loop frame (a hole through each end)
                zl = 0.5 * depth * 0.85
                parts += [box((x, 0.5 * y_under, sz * zl), (t, y_under + overlap, t)) for sz in (-1, 1)]
                parts.append(box((x, 0.5 * t, 0), (t, t, 2 * zl + t)))
        if c.p(0.5):
            parts.append(
                box((0, y_under * c.u(0.2, 0.5), 0), (width * 0.8, c.th(0.045, 0.07), c.th(0.045, 0.07)))
            )
    if has_back:
        parts += _back(c, width, back_h, y_seat, -0.5 * depth, seat_t)
    if c.p(0.25):
        parts += _arms(c, width, depth, y_seat, -0.5 * depth)
    return union(parts)


# ------------------------------------------------------------------------------------------------ lamp


def _shade(c: _Ctx, apex: np.ndarray, axis: np.ndarray, radius: float, length: float) -> list[Manifold]:
    """Lamp shade whose top is at ``apex`` (3,), opening along the unit ``axis`` (3,).

    Closed-top shades are cups joined to the stem at the apex; open-top shades are rings tied to a hub
    on the axis by three spokes (holes, genus > 0).
    """
    kind = c.pick("shade", ["cone", "drum", "dome", "globe", "bell"], [3, 2, 2, 1, 1])
    wall = c.th(0.042, 0.06)
    joint = sphere(apex + 0.5 * wall * axis, max(wall, 0.03 * c.size))
    if kind == "globe":
        return [sphere(apex + 0.9 * radius * axis, radius), joint]
    if kind == "dome":
        center = apex + radius * axis
        cut = cylinder(center, center + 3 * radius * axis, 3 * radius)
        holes = [cut]
        # a small arm shade can be thinner than its wall (lamp seeds 1268, 2227): it stays a solid cap
        # rather than asking Manifold for a sphere of radius <= 0; no draw of c here, so other seeds keep
        # their shapes
        if radius - wall > 0.25 * radius:
            holes.insert(0, sphere(center, radius - wall, segments=28))
        shell = subtract(sphere(center, radius, segments=28), holes)
        return [shell, joint]
    end = apex + length * axis
    r_top = radius * (c.u(0.3, 0.8) if kind in ("cone", "bell") else 1.0)
    closed = c.p(0.5)
    start = apex + wall * axis if closed else apex - wall * axis
    outer = cylinder(apex, end, r_top, radius, segments=28)
    inner = cylinder(start, end + wall * axis, max(r_top - wall, 0.3 * wall), radius - wall, segments=28)
    parts = [subtract(outer, [inner]), joint]
    c.style["shade_top"] = "closed" if closed else "open"
    if closed:
        return parts
    hub = apex + 0.15 * length * axis
    spoke_t = c.th(0.042, 0.05)
    side = np.cross(axis, [0.0, 0.0, 1.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    other = np.cross(axis, side)
    r_at = r_top + (radius - r_top) * 0.15 - 0.5 * wall
    for k in range(3):
        a = 2 * np.pi * k / 3
        rim = hub + r_at * (np.cos(a) * side + np.sin(a) * other)
        parts.append(cylinder(hub, rim, 0.5 * spoke_t, extend=0.5 * wall))
    parts += [sphere(hub, 1.2 * spoke_t), cylinder(apex, hub, 0.5 * spoke_t, extend=spoke_t)]
    return parts


def _lamp(c: _Ctx) -> Manifold:
    kind = c.pick("lamp", ["table", "floor", "desk", "pendant", "multi"], [3, 2, 2, 2, 1])
    height = {
        "table": c.u(0.45, 0.8),
        "floor": c.u(1.2, 1.9),
        "desk": c.u(0.5, 0.9),
        "pendant": c.u(0.6, 1.4),
        "multi": c.u(0.6, 1.2),
    }[kind]
    c.size = height
    up = np.array([0.0, 1.0, 0.0])
    stem_r = 0.5 * c.th(0.042, 0.07)
    parts: list[Manifold] = []
    shade_r = c.u(0.12, 0.3) * height if kind != "floor" else c.u(0.1, 0.2) * height
    shade_len = c.u(0.7, 1.4) * shade_r

    def base(y_top_out: list[float]) -> None:
        b = c.pick("base", ["disk", "square", "dome", "tripod"], [3, 2, 2, 1 if kind == "floor" else 0])
        bt = c.th(0.042, 0.08)
        br = c.u(0.12, 0.25) * height if kind != "floor" else c.u(0.1, 0.16) * height
        if b == "disk":
            parts.append(cylinder((0, 0, 0), (0, bt, 0), br, segments=28))
        elif b == "square":
            parts.append(box((0, 0.5 * bt, 0), (2 * br * 0.85, bt, 2 * br * 0.85)))
        elif b == "dome":
            parts.append(
                ellipsoid((0, 0, 0), (br, max(bt * 1.5, 0.5 * br), br)).trim_by_plane((0, 1, 0), 0.0)
            )
            bt = max(bt * 1.5, 0.5 * br) * 0.8
        else:
            leg_top = np.array([0, height * 0.2, 0])
            for k in range(3):
                a = 2 * np.pi * k / 3
                parts.append(
                    cylinder((br * np.cos(a), 0.5 * stem_r, br * np.sin(a)), leg_top, stem_r, extend=stem_r)
                )
            bt = height * 0.2
        y_top_out.append(bt)

    if kind in ("table", "floor"):
        yt: list[float] = []
        base(yt)
        down = c.p(0.8)
        top_y = height - (0.0 if down else shade_len) - 0.5 * stem_r
        parts.append(cylinder((0, 0.5 * yt[0], 0), (0, top_y, 0), stem_r))
        if c.p(0.35):  # knob on the stem
            parts.append(sphere((0, top_y * c.u(0.3, 0.6), 0), stem_r * c.u(1.6, 3.0)))
        parts += _shade(c, np.array([0.0, top_y, 0.0]), -up if down else up, shade_r, shade_len)
    elif kind == "desk":
        yt = []
        base(yt)
        n_seg = int(c.rng.integers(2, 4))
        p = np.array([0.0, 0.5 * yt[0], 0.0])
        joint_r = stem_r * c.u(1.3, 2.0)
        seg_len = (height - yt[0]) / n_seg * c.u(0.9, 1.3)
        pts = [p]
        ang = c.u(-0.5, 0.3)
        for _k in range(n_seg):
            d = np.array([0.0, np.cos(ang), np.sin(ang)])
            p = p + seg_len * d
            pts.append(p)
            ang += c.u(0.5, 1.3)
        for a, b in zip(pts[:-1], pts[1:]):
            parts.append(cylinder(a, b, stem_r, extend=0.5 * joint_r))
            if c.p(0.5):  # double bar (a hole between them)
                off = np.array([c.th(0.06, 0.1), 0.0, 0.0])
                parts.append(cylinder(a + off, b + off, stem_r, extend=0.5 * joint_r))
                parts += [sphere(a + off, joint_r), sphere(b + off, joint_r)]
            parts.append(sphere(b, joint_r))
        direction = np.array([0.0, -np.cos(ang * 0.5), np.sin(ang * 0.5) * 0.5])
        direction /= np.linalg.norm(direction)
        parts += _shade(c, pts[-1], direction, shade_r * 0.7, shade_len * 0.8)
    elif kind == "pendant":
        ct = c.th(0.042, 0.06)
        parts.append(cylinder((0, height - ct, 0), (0, height, 0), c.u(0.06, 0.15) * height))
        cord_y = height * c.u(0.2, 0.6)
        parts.append(
            cylinder((0, cord_y, 0), (0, height - 0.5 * ct, 0), stem_r * 0.8 if not c.thin else stem_r)
        )
        parts += _shade(c, np.array([0.0, cord_y, 0.0]), -up, shade_r * 1.2, shade_len)
    else:  # multi-arm
        yt = []
        base(yt)
        top_y = height * c.u(0.55, 0.8)
        parts.append(cylinder((0, 0.5 * yt[0], 0), (0, top_y, 0), stem_r * 1.3))
        n = int(c.rng.integers(2, 6))
        reach = c.u(0.2, 0.4) * height
        rise = c.u(-0.05, 0.25) * height
        small = shade_r * c.u(0.4, 0.7)
        phase = c.u(0, 2 * np.pi)
        for k in range(n):
            a = phase + 2 * np.pi * k / n
            mid = np.array([0.5 * reach * np.cos(a), top_y + 0.3 * rise, 0.5 * reach * np.sin(a)])
            tip = np.array([reach * np.cos(a), top_y + rise, reach * np.sin(a)])
            parts += [
                cylinder((0, top_y, 0), mid, stem_r, extend=stem_r),
                cylinder(mid, tip, stem_r, extend=stem_r),
                sphere(mid, stem_r * 1.2),
            ]
            axis = up if c.p(0.5) else -up
            parts += _shade(c, tip, axis, small, small * c.u(0.8, 1.4))
        if c.p(0.5):
            parts.append(sphere((0, top_y, 0), stem_r * 2.5))
    return union(parts)


# -------------------------------------------------------------------------------------------- airplane


def _wing(
    c: _Ctx,
    root: np.ndarray,
    span: float,
    chord_root: float,
    chord_tip: float,
    sweep: float,
    dihedral: float,
    thickness: float,
    side: int,
    *,
    vertical: bool = False,
) -> Manifold:
    """One tapered, swept wing half from ``root`` (3,), as the hull of two flattened ellipsoids."""
    t = 0.5 * thickness
    if vertical:
        tip = root + np.array([0.0, span, -span * np.tan(sweep)])
        r0 = ellipsoid(root, (t, 0.01 * c.size, 0.5 * chord_root), segments=16)
        r1 = ellipsoid(tip, (t, 0.01 * c.size, 0.5 * chord_tip), segments=16)
    else:
        tip = root + np.array([side * span, span * np.tan(dihedral), -span * np.tan(sweep)])
        r0 = ellipsoid(root, (0.01 * c.size, t, 0.5 * chord_root), segments=16)
        r1 = ellipsoid(tip, (0.01 * c.size, t, 0.5 * chord_tip), segments=16)
    return hull([r0, r1])


def _airplane(c: _Ctx) -> Manifold:
    kind = c.pick("plane", ["airliner", "jet", "prop", "glider"], [4, 2, 2, 1])
    length = 1.0
    radius = {
        "airliner": c.u(0.045, 0.075),
        "jet": c.u(0.04, 0.06),
        "prop": c.u(0.04, 0.065),
        "glider": c.u(0.03, 0.045),
    }[kind] * length
    span = {
        "airliner": c.u(0.8, 1.15),
        "jet": c.u(0.45, 0.7),
        "prop": c.u(0.8, 1.2),
        "glider": c.u(1.2, 1.8),
    }[kind] * length
    c.size = max(length, span)
    radius = max(radius, 0.5 * MIN_PART * c.size * 1.2)
    parts: list[Manifold] = []
    # fuselage: hull of consecutive elliptical sections (nose at +z, tail raised)
    nose = c.u(0.08, 0.2)
    tail = c.u(0.2, 0.35)
    tail_up = c.u(0.0, 0.6) * radius
    zs = [0.5, 0.5 - 0.3 * nose, 0.5 - nose, -0.5 + tail, -0.5 + 0.4 * tail, -0.5]
    rs = [0.12, 0.75, 1.0, 1.0, 0.6, 0.25]
    ys = [-0.2 * radius, 0.0, 0.0, 0.0, 0.6 * tail_up, tail_up]
    sq = c.u(0.85, 1.15)
    secs = [
        ellipsoid(
            (0, y, z * length),
            (
                max(r * radius, 0.5 * MIN_PART * c.size),
                max(r * radius * sq, 0.5 * MIN_PART * c.size),
                0.02 * length,
            ),
            segments=18,
        )
        for z, r, y in zip(zs, rs, ys)
    ]
    parts += [hull([a, b]) for a, b in zip(secs[:-1], secs[1:])]
    wing_t = max(c.th(0.042, 0.06), 0.5 * MIN_PART * c.size)
    delta = kind == "jet" and c.p(0.5)
    chord_root = (c.u(0.35, 0.55) if delta else c.u(0.12, 0.25)) * length
    taper = c.u(0.05, 0.25) if delta else c.u(0.3, 0.8)
    sweep = np.radians(c.u(40, 60) if delta else (c.u(20, 38) if kind in ("airliner", "jet") else c.u(-3, 8)))
    dihedral = np.radians(c.u(-3, 8))
    wing_y = c.pick("wing_pos", ["low", "mid", "high"], [3, 1, 2 if kind != "airliner" else 1])
    wy = {"low": -0.55, "mid": 0.0, "high": 0.6}[wing_y] * radius
    wz = c.u(-0.12, 0.1) * length if not delta else c.u(-0.25, -0.1) * length
    half = 0.5 * span
    for side in (-1, 1):
        parts.append(
            _wing(
                c,
                np.array([0.0, wy, wz]),
                half,
                chord_root,
                chord_root * taper,
                sweep,
                dihedral,
                wing_t,
                side,
            )
        )
        if c.p(0.25) and not delta:  # winglet
            tip = np.array([side * half, wy + half * np.tan(dihedral), wz - half * np.tan(sweep)])
            parts.append(
                _wing(
                    c,
                    tip,
                    0.06 * span,
                    chord_root * taper,
                    0.5 * chord_root * taper,
                    np.radians(30),
                    0,
                    wing_t,
                    side,
                    vertical=True,
                )
            )
    # tail
    tz = -0.5 * length + 0.5 * tail * length
    fin_h = c.u(0.1, 0.2) * length
    fin_chord = c.u(0.1, 0.2) * length
    twin = c.p(0.12)
    t_tail = not twin and c.p(0.25)
    tail_t = wing_t
    if not twin:
        parts.append(
            _wing(
                c,
                np.array([0.0, tail_up + 0.5 * radius, tz]),
                fin_h,
                fin_chord,
                fin_chord * c.u(0.4, 0.8),
                np.radians(c.u(20, 45)),
                0,
                tail_t,
                1,
                vertical=True,
            )
        )
    if not delta or c.p(0.3):
        hs_span = c.u(0.12, 0.22) * length
        hs_y = tail_up + (0.5 * radius + fin_h * 0.95 if t_tail else 0.0)
        hs_z = tz - (fin_h * 0.95 * np.tan(np.radians(30)) if t_tail else 0.0)
        for side in (-1, 1):
            parts.append(
                _wing(
                    c,
                    np.array([0.0, hs_y, hs_z]),
                    hs_span,
                    0.8 * fin_chord,
                    0.4 * fin_chord,
                    np.radians(c.u(15, 35)),
                    np.radians(c.u(0, 8)),
                    tail_t,
                    side,
                )
            )
            if twin:
                parts.append(
                    _wing(
                        c,
                        np.array([side * hs_span * 0.9, hs_y, hs_z - 0.05]),
                        fin_h * 0.7,
                        0.6 * fin_chord,
                        0.4 * fin_chord,
                        np.radians(30),
                        0,
                        tail_t,
                        1,
                        vertical=True,
                    )
                )
    # engines
    eng = c.pick(
        "engines",
        ["none", "wing2", "wing4", "rear2"],
        {"airliner": [0, 5, 2, 1], "jet": [3, 0, 0, 2], "prop": [3, 2, 1, 0], "glider": [1, 0, 0, 0]}[kind],
    )
    er = max(c.u(0.025, 0.045) * length, 0.5 * MIN_PART * c.size * 1.1)
    el = c.u(0.1, 0.2) * length
    if eng in ("wing2", "wing4"):
        fracs = [c.u(0.25, 0.4)] if eng == "wing2" else [c.u(0.2, 0.3), c.u(0.5, 0.65)]
        for f in fracs:
            for side in (-1, 1):
                s = f * half
                wing_point = np.array([side * s, wy + s * np.tan(dihedral), wz - s * np.tan(sweep)])
                center = wing_point + np.array([0.0, -er - 0.5 * wing_t, 0.2 * chord_root])
                parts.append(
                    cylinder(
                        center - np.array([0, 0, 0.5 * el]),
                        center + np.array([0, 0, 0.5 * el]),
                        er * 0.8,
                        er,
                        segments=16,
                    )
                )
                parts.append(
                    box(0.5 * (center + wing_point), (0.6 * wing_t + 0.02 * c.size, er + wing_t, 0.5 * el))
                )
                if kind == "prop":  # propeller on the nacelle
                    hubp = center + np.array([0, 0, 0.5 * el])
                    parts.append(sphere(hubp, 0.7 * er))
                    parts.append(box(hubp, (0.04 * c.size, 5 * er, 0.04 * c.size)))
    elif eng == "rear2":
        for side in (-1, 1):
            center = np.array(
                [side * (radius + er * 1.2), 0.3 * radius + 0.5 * tail_up, tz + 0.6 * tail * length]
            )
            parts.append(
                cylinder(
                    center - np.array([0, 0, 0.5 * el]),
                    center + np.array([0, 0, 0.5 * el]),
                    er * 0.8,
                    er,
                    segments=16,
                )
            )
            parts.append(
                box((0.5 * center[0], center[1], center[2]), (abs(center[0]), 0.045 * c.size, 0.4 * el))
            )
    if kind == "prop" and eng == "none":  # nose propeller
        tipz = 0.5 * length
        parts.append(sphere((0, -0.2 * radius, tipz), 0.8 * radius))
        nb = int(c.rng.integers(2, 5))
        blade = c.u(0.12, 0.2) * length
        for k in range(nb):
            a = 2 * np.pi * k / nb
            d = np.array([np.cos(a), np.sin(a), 0.0])
            parts.append(
                _slanted_bar(
                    np.array([0, -0.2 * radius, tipz]),
                    np.array([0, -0.2 * radius, tipz]) + blade * d,
                    0.05 * c.size,
                    0.045 * c.size,
                )
            )
    return union(parts)


_FAMILIES: dict[str, Callable[[_Ctx], Manifold]] = {
    "chair": _chair,
    "table": _table,
    "lamp": _lamp,
    "bench": _bench,
    "airplane": _airplane,
}


def _check_category(category: str) -> None:
    if category not in CATEGORY_IDS:
        raise NvmgError(f"unknown shape category {category!r}; expected one of {', '.join(CATEGORIES)}")


def generate_solid(category: str, seed: int) -> tuple[Manifold, dict]:
    """Draw one shape of ``category`` as a ``manifold3d.Manifold`` (model units, not normalised).

    Returns:
        ``(solid, info)`` with ``info`` = ``{"category", "seed", "attempt", "style"}``: the styles
        drawn for each part, and how many redraws were needed for a single connected solid.

    Raises:
        NvmgError: Unknown category or negative seed.
    """
    _check_category(category)
    if int(seed) < 0:
        raise NvmgError(f"seed must be >= 0, got {seed}")
    solid = None
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), CATEGORY_IDS[category], attempt]))
        ctx = _Ctx(rng)
        solid = _FAMILIES[category](ctx)
        if not solid.is_empty() and component_count(solid) == 1:
            style = {k: v for k, v in ctx.style.items() if not k.startswith("_")}
            return solid, {
                "category": category,
                "seed": int(seed),
                "attempt": attempt,
                "style": style,
                "thin": ctx.thin,
            }
    # last resort (never observed in tests): keep the largest body, so the result is still one solid
    bodies = sorted(solid.decompose(), key=lambda b: b.volume(), reverse=True)
    return bodies[0], {
        "category": category,
        "seed": int(seed),
        "attempt": MAX_ATTEMPTS,
        "style": {},
        "thin": False,
        "largest_body_only": True,
    }


def generate_shape(category: str, seed: int) -> trimesh.Trimesh:
    """Generate one watertight, single-solid shape of ``category``, normalised to the unit cube.

    Args:
        category: One of :data:`CATEGORIES` (``chair``, ``table``, ``lamp``, ``bench``, ``airplane``).
        seed: Non-negative integer; the same ``(category, seed)`` always gives the same mesh.

    Returns:
        ``trimesh.Trimesh`` with vertices (V, 3) float64 in [0,1]^3 (bounding box centred at 0.5,
        longest side 1, unitless) and faces (F, 3) int64, outward oriented. ``mesh.metadata`` holds
        ``category``, ``seed`` and the drawn ``style`` per part.

    Raises:
        NvmgError: Unknown category or negative seed.
    """
    solid, info = generate_solid(category, seed)
    mesh = to_trimesh(solid)
    mesh.vertices = normalize_to_unit_cube(np.asarray(mesh.vertices))
    mesh.metadata.update(info)
    return mesh


def generate_shapes(category: str, n: int, seed: int = 0) -> list[trimesh.Trimesh]:
    """Generate ``n`` shapes of ``category``: shape ``i`` is ``generate_shape(category, seed + i)``.

    Raises:
        NvmgError: Unknown category, ``n < 1`` or negative seed.
    """
    check_count(n)
    return [generate_shape(category, seed + i) for i in range(n)]


def check_count(n: int) -> None:
    """Raise :class:`NvmgError` unless ``n`` is a positive integer."""
    if int(n) != n or n < 1:
        raise NvmgError(f"number of shapes must be >= 1, got {n}")


def resolve_categories(spec: str | list[str] | tuple[str, ...]) -> list[str]:
    """Parse ``"all"``, ``"chair,table"`` or a list into a validated list of category names."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        item = item.strip()
        if item == "all":
            out.extend(c for c in CATEGORIES if c not in out)
        elif item:
            _check_category(item)
            if item not in out:
                out.append(item)
    if not out:
        raise NvmgError("no category given")
    return out
