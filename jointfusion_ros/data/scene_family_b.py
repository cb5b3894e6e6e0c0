"""Scene family B: a second, independently written generator of indoor scenes.

Family A (`scenes.generate_scene`) builds each class from one recipe. A network trained on it
learns those recipes (a sofa is a box with a back and two arms; a cabinet is one plain box).
Family B builds the same ScanNet-20 classes from other part grammars: sofas with legs, seat and
back cushions, optional arms and sectional shapes; cabinets, wardrobes, sideboards and
nightstands with door panels, handles and plinths; bookshelves with back panels filled with books
of random sizes and colours; doors with frames, handles and glass panes; pictures with frames and
image-like content; windows with frames, mullions and an outside view; curtains in folds; and
clutter of class 0 on the floor and on furniture. Rooms have baseboards and wall objects on all
four walls, materials come from a wider set (`appearance.EXTRA_KINDS`), and each scene has its
own light with cast shadows. It shares only the primitives, the scene container and the camera
path with family A.
"""

from __future__ import annotations

import math

import numpy as np

from jointfusion_ros.data.analytic import AnalyticScene, Sphere
from jointfusion_ros.data.appearance import random_lighting
from jointfusion_ros.data.scenes import (BATHTUB, BED, BOOKSHELF, CABINET, CHAIR, COUNTER, CURTAIN, DESK, DOOR,
                                         FLOOR, FRIDGE, OTHER, PICTURE, SINK, SOFA, TABLE, TOILET, WALL, WINDOW,
                                         Cylinder,
                                         IndoorScene, OrientedBox, Room, _trajectory, random_materials)

CLUTTER = 0  # not a ScanNet-20 class: ignored by the losses and the scores

KINDS_B = ("sofa", "armchair", "chair", "table", "coffee_table", "desk", "cabinet", "wardrobe", "sideboard",
           "nightstand", "bookshelf", "bed", "fridge", "counter", "sink", "toilet", "bathtub", "lamp", "stand",
           "clutter")
FOOTPRINT_B = {"sofa": 1.2, "armchair": 0.5, "chair": 0.32, "table": 0.7, "coffee_table": 0.6, "desk": 0.8,
               "cabinet": 0.5, "wardrobe": 0.65, "sideboard": 0.8, "nightstand": 0.3, "bookshelf": 0.6, "bed": 1.2,
               "fridge": 0.5, "counter": 0.8, "sink": 0.4, "toilet": 0.4, "bathtub": 0.85, "lamp": 0.3, "stand": 0.4,
               "clutter": 0.25}
KIND_WEIGHTS = {"sofa": 2.0, "armchair": 1.0, "chair": 1.5, "table": 1.5, "coffee_table": 1.0, "desk": 1.0,
                "cabinet": 1.5, "wardrobe": 1.0, "sideboard": 1.0, "nightstand": 0.7, "bookshelf": 1.5, "bed": 1.2,
                "fridge": 0.7, "counter": 0.8, "sink": 0.6, "toilet": 0.6, "bathtub": 0.6, "lamp": 0.8, "stand": 0.8,
                "clutter": 1.0}
AGAINST_WALL = {"sofa", "cabinet", "wardrobe", "sideboard", "nightstand", "bookshelf", "bed", "fridge", "counter",
                "sink", "toilet", "bathtub", "desk"}


class _Builder:
    """Parts of one piece of furniture in its own frame (x right, y forward, z up) at (x, y, yaw)."""

    def __init__(self, x: float, y: float, yaw: float) -> None:
        self.x, self.y, self.yaw = x, y, yaw
        self.c, self.s = math.cos(yaw), math.sin(yaw)
        self.parts: list = []

    def at(self, dx: float, dy: float) -> tuple[float, float]:
        return self.x + self.c * dx - self.s * dy, self.y + self.s * dx + self.c * dy

    def box(self, dx: float, dy: float, z0: float, z1: float, hx: float, hy: float, label: int, m: int) -> None:
        px, py = self.at(dx, dy)
        self.parts.append(OrientedBox((px, py, (z0 + z1) / 2), (hx, hy, (z1 - z0) / 2), self.yaw, label, m))

    def cyl(self, dx: float, dy: float, z0: float, z1: float, r: float, label: int, m: int) -> None:
        self.parts.append(Cylinder(self.at(dx, dy), z0, z1, r, label, m))


def _sofa(b: _Builder, rng: np.random.Generator, mat, label: int = SOFA, seats: int | None = None) -> None:  # noqa: ANN001
    n = int(rng.integers(2, 4)) if seats is None else seats
    seat_w = rng.uniform(0.25, 0.33)
    arm = rng.uniform(0.08, 0.18) if rng.random() < 0.8 else 0.0
    w = n * seat_w + arm  # half width
    d, base0, base1 = rng.uniform(0.38, 0.48), rng.uniform(0.08, 0.15), rng.uniform(0.25, 0.32)
    frame, cushion = mat(), mat()
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.cyl(sx * (w - 0.05), sy * (d - 0.05), 0.0, base0, 0.02, label, mat())
    b.box(0, 0, base0, base1, w, d, label, frame)
    for i in range(n):
        cx = -w + arm + seat_w * (2 * i + 1)
        b.box(cx, 0.06, base1, base1 + rng.uniform(0.1, 0.14), seat_w - 0.01, d - 0.1, label, cushion)
        b.box(cx, -d + 0.1, base1, base1 + rng.uniform(0.4, 0.5), seat_w - 0.01, 0.08, label, cushion)
    b.box(0, -d + 0.03, base1, base1 + rng.uniform(0.45, 0.55), w, 0.03, label, frame)
    if arm:
        arm_top = base1 + rng.uniform(0.18, 0.32)
        for sx in (-1, 1):
            b.box(sx * (w - arm / 2), 0, base1, arm_top, arm / 2, d, label, frame)
    if label == SOFA and rng.random() < 0.35:  # a sectional: a chaise along one end
        sx = 1 if rng.random() < 0.5 else -1
        b.box(sx * (w - seat_w), d + 0.45, base0, base1 + 0.12, seat_w, 0.45, label, cushion)


def _chair(b: _Builder, rng: np.random.Generator, mat) -> None:  # noqa: ANN001
    m, h = mat(), rng.uniform(0.43, 0.5)
    if rng.random() < 0.3:  # a stool: round seat on three or four legs
        b.cyl(0, 0, h - 0.04, h, rng.uniform(0.15, 0.2), CHAIR, m)
        for k in range(int(rng.integers(3, 5))):
            a = 2 * math.pi * k / 4 + 0.3
            b.cyl(0.1 * math.cos(a), 0.1 * math.sin(a), 0, h - 0.04, 0.014, CHAIR, m)
        return
    w = rng.uniform(0.19, 0.24)
    b.box(0, 0, h - 0.05, h, w, w, CHAIR, m)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.cyl(sx * (w - 0.03), sy * (w - 0.03), 0, h - 0.05, 0.016, CHAIR, m)
    top = h + rng.uniform(0.35, 0.5)
    for sx in (-1, 1):
        b.box(sx * (w - 0.015), -w + 0.015, h, top, 0.015, 0.015, CHAIR, m)
    b.box(0, -w + 0.015, top - 0.08, top, w, 0.012, CHAIR, m)
    for k in range(int(rng.integers(0, 4))):  # back slats
        b.box(-w + 2 * w * (k + 1) / 4 if k < 3 else 0, -w + 0.015, h, top - 0.08, 0.01, 0.01, CHAIR, m)


def _table(b: _Builder, rng: np.random.Generator, mat, low: bool = False) -> None:  # noqa: ANN001
    m = mat()
    h = rng.uniform(0.38, 0.48) if low else rng.uniform(0.7, 0.78)
    if rng.random() < 0.4:  # round, on a pedestal
        r = rng.uniform(0.3, 0.55)
        b.cyl(0, 0, h - 0.03, h, r, TABLE, m)
        b.cyl(0, 0, 0.03, h - 0.03, rng.uniform(0.03, 0.06), TABLE, m)
        b.cyl(0, 0, 0.0, 0.03, r * 0.5, TABLE, m)
        return
    w, d = rng.uniform(0.35, 0.8), rng.uniform(0.3, 0.5)
    b.box(0, 0, h - 0.035, h, w, d, TABLE, m)
    b.box(0, 0, h - 0.12, h - 0.035, w - 0.06, d - 0.06, TABLE, mat())  # apron
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(sx * (w - 0.06), sy * (d - 0.06), 0, h - 0.035, 0.025, 0.025, TABLE, m)
    if low and rng.random() < 0.5:
        b.box(0, 0, 0.1, 0.12, w - 0.06, d - 0.06, TABLE, m)  # a lower shelf


def _case(b: _Builder, rng: np.random.Generator, mat, label: int, w: float, d: float, h: float,  # noqa: ANN001
          n_doors: int) -> None:
    """A carcass on a recessed plinth with door (or drawer) panels and handles on its front (+y)."""
    body, front, handle = mat(), mat(), mat()
    plinth = rng.uniform(0.04, 0.1)
    b.box(0, -0.02, 0, plinth, w - 0.02, d - 0.04, label, body)
    b.box(0, 0, plinth, h, w, d, label, body)
    drawers = label != CABINET or rng.random() < 0.4
    for i in range(n_doors):
        if drawers and label in (CABINET, DESK, COUNTER) and h < 1.0:  # stacked drawer fronts
            z0 = plinth + (h - plinth) * i / n_doors
            z1 = plinth + (h - plinth) * (i + 1) / n_doors
            b.box(0, d + 0.008, z0 + 0.005, z1 - 0.005, w - 0.01, 0.008, label, front)
            b.box(0, d + 0.025, (z0 + z1) / 2 - 0.01, (z0 + z1) / 2 + 0.01, min(0.08, w / 3), 0.01, label, handle)
        else:  # side-by-side doors
            cx = -w + w * (2 * i + 1) / n_doors
            b.box(cx, d + 0.008, plinth + 0.01, h - 0.01, w / n_doors - 0.006, 0.008, label, front)
            hx = cx + (w / n_doors - 0.06) * (1 if i % 2 == 0 else -1)
            b.box(hx, d + 0.025, plinth + (h - plinth) * 0.55, plinth + (h - plinth) * 0.55 + rng.uniform(0.08, 0.3),
                  0.01, 0.01, label, handle)


def _bookshelf(b: _Builder, rng: np.random.Generator, mat) -> None:  # noqa: ANN001
    w, d, h, m = rng.uniform(0.35, 0.6), rng.uniform(0.13, 0.2), rng.uniform(1.0, 2.1), mat()
    for sx in (-1, 1):
        b.box(sx * (w - 0.01), 0, 0, h, 0.01, d, BOOKSHELF, m)
    b.box(0, -d + 0.005, 0, h, w, 0.005, BOOKSHELF, mat() if rng.random() < 0.5 else m)
    levels = np.linspace(0.03, h - 0.015, int(rng.integers(4, 8)))
    for z in levels:
        b.box(0, 0, z - 0.015, z + 0.015, w - 0.02, d, BOOKSHELF, m)
    for z0, z1 in zip(levels[:-1], levels[1:]):
        x = -w + 0.02
        gap = z1 - z0 - 0.03
        while x < w - 0.08 and gap > 0.1:
            t = rng.uniform(0.012, 0.045)
            if rng.random() < 0.15:  # an empty stretch
                x += rng.uniform(0.05, 0.2)
                continue
            bh = gap * rng.uniform(0.55, 0.95)
            bd = d * rng.uniform(0.6, 0.95)
            b.box(x + t, -d + bd + 0.01, z0 + 0.015, z0 + 0.015 + bh, t, bd, BOOKSHELF, mat())
            x += 2 * t + 0.002


def _bed(b: _Builder, rng: np.random.Generator, mat) -> None:  # noqa: ANN001
    w, d, frame = rng.uniform(0.45, 0.85), rng.uniform(0.95, 1.05), mat()
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(sx * (w - 0.04), sy * (d - 0.04), 0, 0.12, 0.03, 0.03, BED, frame)
    b.box(0, 0, 0.12, 0.3, w, d, BED, frame)
    b.box(0, 0, 0.3, rng.uniform(0.48, 0.58), w - 0.03, d - 0.03, BED, mat())  # mattress
    top = 0.58
    b.box(0, 0.25, top - 0.1, top + 0.03, w + 0.02, d * 0.7, BED, mat())  # blanket
    for sx in ((-1, 1) if w > 0.6 else (0,)):
        b.box(sx * w * 0.5, -d + 0.25, top - 0.05, top + 0.1, w * 0.42 if sx else w * 0.8, 0.15, BED, mat())
    b.box(0, -d - 0.03, 0, rng.uniform(0.8, 1.2), w + 0.03, 0.03, BED, frame)  # headboard


def _bathroom(kind: str, b: _Builder, rng: np.random.Generator, mat) -> None:  # noqa: ANN001
    m = mat()
    if kind == "toilet":
        b.cyl(0, 0.08, 0.0, 0.4, rng.uniform(0.17, 0.21), TOILET, m)
        b.box(0, -0.18, 0.0, 0.35, 0.12, 0.1, TOILET, m)
        b.box(0, -0.2, 0.4, rng.uniform(0.7, 0.85), 0.19, 0.08, TOILET, m)  # tank
        b.cyl(0, 0.08, 0.4, 0.43, 0.2, TOILET, mat())  # seat
    elif kind == "sink":
        _case(b, rng, mat, SINK, rng.uniform(0.25, 0.4), 0.22, 0.8, 2)
        b.cyl(0, 0.0, 0.8, 0.9, rng.uniform(0.14, 0.2), SINK, m)
        b.box(0, -0.17, 0.9, 1.05, 0.02, 0.02, SINK, mat())  # tap
    else:  # bathtub
        w, d, h, t = rng.uniform(0.7, 0.85), rng.uniform(0.33, 0.4), rng.uniform(0.5, 0.6), rng.uniform(0.05, 0.09)
        b.box(0, 0, 0, 0.1, w, d, BATHTUB, m)
        for sy in (-1, 1):
            b.box(0, sy * (d - t), 0, h, w, t, BATHTUB, m)
        for sx in (-1, 1):
            b.box(sx * (w - t), 0, 0, h, t, d, BATHTUB, m)


def _clutter(b: _Builder, rng: np.random.Generator, mat, z0: float = 0.0) -> None:  # noqa: ANN001
    for _ in range(int(rng.integers(1, 4))):
        dx, dy = rng.uniform(-0.12, 0.12, 2)
        kind = rng.integers(3)
        if kind == 0:
            s = rng.uniform(0.03, 0.15, 3)
            b.box(dx, dy, z0, z0 + 2 * s[2], s[0], s[1], CLUTTER, mat())
        elif kind == 1:
            b.cyl(dx, dy, z0, z0 + rng.uniform(0.05, 0.35), rng.uniform(0.02, 0.1), CLUTTER, mat())
        else:
            r = rng.uniform(0.04, 0.12)
            px, py = b.at(dx, dy)
            b.parts.append(Sphere((px, py, z0 + r), r, CLUTTER, mat()))


def furniture_b(kind: str, x: float, y: float, yaw: float, rng: np.random.Generator, mat) -> list:  # noqa: ANN001
    """Parts of one family-B piece at (x, y) on the floor, its front facing +y rotated by `yaw`."""
    b = _Builder(x, y, yaw)
    if kind == "sofa":
        _sofa(b, rng, mat)
    elif kind == "armchair":
        _sofa(b, rng, mat, CHAIR, seats=1)
    elif kind == "chair":
        _chair(b, rng, mat)
    elif kind in ("table", "coffee_table"):
        _table(b, rng, mat, low=kind == "coffee_table")
        if rng.random() < 0.6:
            _clutter(b, rng, mat, z0=0.45 if kind == "coffee_table" else 0.78)
    elif kind == "desk":
        w, d, h = rng.uniform(0.5, 0.8), rng.uniform(0.3, 0.4), rng.uniform(0.72, 0.78)
        m = mat()
        b.box(0, 0, h - 0.03, h, w, d, DESK, m)
        b.box(-w + 0.02, 0, 0, h - 0.03, 0.02, d - 0.02, DESK, m)
        b.parts += _sub_case(b, rng, mat, DESK, w * 0.3, d - 0.03, h - 0.03, w * 0.65)
        if rng.random() < 0.6:
            _clutter(b, rng, mat, z0=h)
    elif kind == "cabinet":
        _case(b, rng, mat, CABINET, rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.3), rng.uniform(0.6, 1.2),
              int(rng.integers(1, 4)))
    elif kind == "wardrobe":
        _case(b, rng, mat, CABINET, rng.uniform(0.45, 0.75), rng.uniform(0.25, 0.32), rng.uniform(1.8, 2.2),
              int(rng.integers(2, 4)))
    elif kind == "sideboard":
        _case(b, rng, mat, CABINET, rng.uniform(0.6, 0.9), rng.uniform(0.2, 0.25), rng.uniform(0.55, 0.85),
              int(rng.integers(2, 5)))
        if rng.random() < 0.5:
            _clutter(b, rng, mat, z0=0.85)
    elif kind == "nightstand":
        _case(b, rng, mat, CABINET, rng.uniform(0.2, 0.27), rng.uniform(0.18, 0.22), rng.uniform(0.45, 0.6), 2)
    elif kind == "bookshelf":
        _bookshelf(b, rng, mat)
    elif kind == "bed":
        _bed(b, rng, mat)
    elif kind == "fridge":
        w, d, h = rng.uniform(0.3, 0.45), rng.uniform(0.3, 0.35), rng.uniform(1.5, 2.0)
        m, split = mat(), rng.uniform(0.55, 0.7)
        b.box(0, 0, 0, h, w, d, FRIDGE, m)
        b.box(0, d + 0.01, 0.02, h * split - 0.01, w - 0.005, 0.01, FRIDGE, m)
        b.box(0, d + 0.01, h * split + 0.01, h - 0.01, w - 0.005, 0.01, FRIDGE, m)
        for z0, z1 in ((h * split - 0.35, h * split - 0.05), (h * split + 0.05, h * split + 0.3)):
            b.box(w - 0.05, d + 0.035, z0, z1, 0.012, 0.012, FRIDGE, mat())
    elif kind == "counter":
        w, d = rng.uniform(0.6, 1.0), rng.uniform(0.27, 0.32)
        _case(b, rng, mat, COUNTER, w, d, 0.86, int(rng.integers(2, 5)))
        b.box(0, 0.02, 0.86, 0.9, w + 0.02, d + 0.03, COUNTER, mat())
        if rng.random() < 0.5:
            _clutter(b, rng, mat, z0=0.9)
    elif kind in ("toilet", "sink", "bathtub"):
        _bathroom(kind, b, rng, mat)
    elif kind == "lamp":  # other furniture: a floor lamp with a drum shade on a tripod or a disc
        h, m = rng.uniform(1.2, 1.8), mat()
        if rng.random() < 0.5:
            b.cyl(0, 0, 0, 0.025, rng.uniform(0.12, 0.2), OTHER, m)
        else:
            for k in range(3):
                a = 2 * math.pi * k / 3
                b.cyl(0.12 * math.cos(a), 0.12 * math.sin(a), 0, 0.5, 0.012, OTHER, m)
        b.cyl(0, 0, 0.02, h, rng.uniform(0.01, 0.02), OTHER, m)
        b.cyl(0, 0, h - 0.05, h + rng.uniform(0.18, 0.3), rng.uniform(0.12, 0.22), OTHER, mat())
    elif kind == "stand":  # other furniture: an ottoman, a plant stand or a trolley
        m = mat()
        if rng.random() < 0.5:
            b.box(0, 0, 0, rng.uniform(0.35, 0.45), rng.uniform(0.2, 0.35), rng.uniform(0.2, 0.35), OTHER, m)
        else:
            w, h = rng.uniform(0.15, 0.3), rng.uniform(0.5, 0.9)
            for z in np.linspace(0.05, h, int(rng.integers(2, 4))):
                b.box(0, 0, z - 0.015, z, w, w, OTHER, m)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    b.cyl(sx * (w - 0.02), sy * (w - 0.02), 0, h, 0.012, OTHER, m)
    elif kind == "clutter":
        _clutter(b, rng, mat)
    else:
        raise ValueError(f"unknown family-B furniture kind {kind!r}")
    return b.parts


def _sub_case(b: _Builder, rng: np.random.Generator, mat, label: int, w: float, d: float, h: float,  # noqa: ANN001
              dx: float) -> list:
    """A drawer unit under a desk top, offset by dx along the desk."""
    sub = _Builder(*b.at(dx - w, 0.0), b.yaw)
    _case(sub, rng, mat, label, w, d, h, int(rng.integers(2, 4)))
    return sub.parts


# ---------------------------------------------------------------------- walls and rooms
def _wall_piece(kind: str, wall: _Builder, u: float, half_w: float, hz: float, rng: np.random.Generator,
                mat) -> tuple[list, float]:  # noqa: ANN001
    """Parts of a wall object centred `u` along a wall (the builder's x axis; +y into the room),
    and the radius of the floor it keeps free in front of it (0: none; a door's swing, a
    floor-length curtain)."""
    b = _Builder(*wall.at(u, 0.0), wall.yaw)
    if kind == "door":
        w, h, frame = min(half_w, rng.uniform(0.4, 0.5)), rng.uniform(2.0, 2.15), mat()
        for sx in (-1, 1):
            b.box(sx * (w + 0.03), 0.015, 0, h + 0.05, 0.03, 0.015, DOOR, frame)
        b.box(0, 0.015, h, h + 0.08, w + 0.06, 0.015, DOOR, frame)
        leaf = mat()
        b.box(0, 0.01, 0, h, w, 0.01, DOOR, leaf)
        hx = (w - 0.08) * (1 if rng.random() < 0.5 else -1)
        b.box(hx, 0.05, 0.95, 1.0, 0.02, 0.03, DOOR, mat())
        if rng.random() < 0.4:  # a glass pane in the leaf
            b.box(0, 0.022, h * 0.55, h - 0.15, w * 0.6, 0.003, DOOR, mat())
        return b.parts, 0.7
    if kind == "window":
        w, z0, z1, frame = min(half_w, rng.uniform(0.35, 0.7)), rng.uniform(0.7, 1.0), rng.uniform(1.8, 2.2), mat()
        z1 = min(z1, hz - 0.15)
        b.box(0, 0.01, z0, z1, w, 0.01, WINDOW, mat())  # the view outside (image-like material)
        t = rng.uniform(0.025, 0.05)
        for sx in (-1, 1):
            b.box(sx * (w - t), 0.03, z0, z1, t, 0.03, WINDOW, frame)
        for z in (z0, z1):
            b.box(0, 0.03, z - t, z + t, w, 0.03, WINDOW, frame)
        for k in range(int(rng.integers(0, 3))):  # mullions
            b.box(-w + 2 * w * (k + 1) / 3, 0.025, z0, z1, 0.012, 0.025, WINDOW, frame)
        if rng.random() < 0.5:
            b.box(0, 0.025, (z0 + z1) / 2 - 0.012, (z0 + z1) / 2 + 0.012, w, 0.025, WINDOW, frame)
        b.box(0, 0.07, z0 - 0.04, z0, w + 0.05, 0.07, WINDOW, frame)  # sill
        return b.parts, 0.0
    if kind == "picture":
        w, hh = min(half_w, rng.uniform(0.12, 0.5)), rng.uniform(0.1, 0.4)
        zc = rng.uniform(1.2, min(1.8, hz - hh - 0.2))
        fw, depth, frame = rng.uniform(0.015, 0.05), rng.uniform(0.01, 0.03), mat()
        b.box(0, 0.006, zc - hh, zc + hh, w, 0.006, PICTURE, mat())  # canvas
        for sx in (-1, 1):
            b.box(sx * (w - fw), depth, zc - hh, zc + hh, fw, depth, PICTURE, frame)
        for sz in (-1, 1):
            b.box(0, depth, zc + sz * (hh - fw) - fw, zc + sz * (hh - fw) + fw, w, depth, PICTURE, frame)
        return b.parts, 0.0
    # curtain: folds at alternating depths, hanging from near the ceiling
    w, top, m = min(half_w, rng.uniform(0.3, 0.7)), hz - rng.uniform(0.05, 0.25), mat()
    bottom = rng.choice([0.02, rng.uniform(0.8, 1.1)])
    n = int(rng.integers(4, 9))
    for k in range(n):
        fx = -w + w * (2 * k + 1) / n
        b.box(fx, 0.04 + 0.025 * (k % 2), bottom, top, w / n + 0.01, 0.012, CURTAIN, m)
    return b.parts, (0.3 if bottom < 0.1 else 0.0)


def generate_scene_b(seed: int, n_frames: int = 100, n_objects: tuple[int, int] = (7, 14)) -> IndoorScene:
    """A random family-B room with furniture, a light and a camera path (same seed, same scene)."""
    rng = np.random.default_rng([seed, 0xB])
    lx, ly, hz = rng.uniform(3.2, 6.5), rng.uniform(2.8, 5.5), rng.uniform(2.3, 3.2)
    boxes = [((0.0, 0.0, -0.1), (lx, ly, hz))]
    wing_x = 0.0
    if rng.random() < 0.35:  # a wing along +y
        wing_x = rng.uniform(1.5, lx * 0.6)
        boxes.append(((0.0, ly - 0.01, -0.1), (wing_x, ly + rng.uniform(1.2, 2.2), hz)))
    room = Room(tuple(boxes), WALL, 0)
    n_mat = 64
    materials = random_materials(rng, n_mat)
    mat = lambda: int(rng.integers(1, n_mat))  # noqa: E731
    lo, hi = room.bounds
    parts: list = [room, OrientedBox(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, -0.05),
                                     ((hi[0] - lo[0]) / 2 + 1.0, (hi[1] - lo[1]) / 2 + 1.0, 0.05), 0.0, FLOOR, mat())]
    # the first box's four walls: (origin, yaw, length); the builder's +y points into the room
    walls = [((0.0, 0.0), 0.0, lx), ((lx, ly), math.pi, lx), ((lx, 0.0), math.pi / 2, ly),
             ((0.0, ly), -math.pi / 2, ly)]
    board, board_h = mat(), rng.uniform(0.05, 0.12)
    placed: list[tuple[float, float, float]] = []
    for (ox, oy), yaw, length in walls:
        wall = _Builder(ox, oy, yaw)
        # the wall y = ly is open to the wing (if any) for x < wing_x: u = lx - x along it
        solid = length - wing_x if yaw == math.pi else length
        if rng.random() < 0.7:  # baseboard
            wall.box(solid / 2, 0.008, 0, board_h, solid / 2, 0.008, WALL, board)
        parts += wall.parts
        n_slots = max(1, int(solid // 1.3))
        centres = (np.arange(n_slots) + 0.5) * solid / n_slots
        for u in centres:
            kind = rng.choice(["door", "window", "picture", "curtain", "none"], p=[0.15, 0.25, 0.3, 0.1, 0.2])
            if kind == "none":
                continue
            half = 0.42 * solid / n_slots
            piece, clear_m = _wall_piece(str(kind), wall, float(u), half, hz, rng, mat)
            parts += piece
            if clear_m > 0:  # a circle of that radius just in front of it
                placed.append((*wall.at(float(u), clear_m), clear_m))
    n_obj = int(rng.integers(n_objects[0], n_objects[1] + 1))
    parts += _place_pieces(rng, boxes, placed, n_obj, mat)
    geometry = AnalyticScene(tuple(parts))
    poses = _trajectory(rng, geometry, boxes, hz, n_frames)
    lighting = random_lighting(rng, np.asarray(boxes[0][0], float), np.asarray(boxes[0][1], float))
    return IndoorScene(seed, geometry, materials, tuple(poses), lighting, "b")


def _place_pieces(rng: np.random.Generator, boxes: list, placed: list, n: int, mat) -> list:  # noqa: ANN001
    """Parts of up to n pieces of furniture: kinds drawn by `KIND_WEIGHTS`, the largest placed
    first (big pieces fit only into an emptier room), most against a wall, none overlapping
    `placed` (footprint circles, extended with each piece placed)."""
    weights = np.array([KIND_WEIGHTS[k] for k in KINDS_B])
    kinds = sorted(rng.choice(KINDS_B, size=n, p=weights / weights.sum()), key=lambda k: -FOOTPRINT_B[str(k)])
    parts: list = []
    for kind in map(str, kinds):
        r = FOOTPRINT_B[kind]
        for _ in range(40):
            blo, bhi = boxes[int(rng.integers(len(boxes)))]
            if kind in AGAINST_WALL and rng.random() < 0.8:  # backed against one of the box's walls
                side = int(rng.integers(4))
                span = (blo[0] + r, bhi[0] - r) if side < 2 else (blo[1] + r, bhi[1] - r)
                if span[1] <= span[0]:
                    continue
                t = rng.uniform(*span)
                piece_seed = int(rng.integers(2**62))
                back = rng.uniform(0.01, 0.05)
                back -= _back_extent(furniture_b(kind, 0.0, 0.0, 0.0, np.random.default_rng(piece_seed), mat))
                x, y, yaw = [(t, blo[1] + back, 0.0), (t, bhi[1] - back, math.pi),
                             (blo[0] + back, t, -math.pi / 2), (bhi[0] - back, t, math.pi / 2)][side]
                piece_rng = np.random.default_rng(piece_seed)
            else:
                if bhi[0] - blo[0] <= 2 * r + 0.4 or bhi[1] - blo[1] <= 2 * r + 0.4:
                    continue
                x = rng.uniform(blo[0] + r + 0.2, bhi[0] - r - 0.2)
                y = rng.uniform(blo[1] + r + 0.2, bhi[1] - r - 0.2)
                yaw = float(rng.uniform(0, 2 * math.pi))
                piece_rng = rng
            if any(math.hypot(x - px, y - py) < r + pr for px, py, pr in placed):
                continue
            parts += furniture_b(kind, x, y, yaw, piece_rng, mat)
            placed.append((x, y, r))
            break
    return parts


def _back_extent(parts: list) -> float:
    """The lowest local y reached by the parts of a piece built at the origin with yaw 0."""
    lows = []
    for p in parts:
        if isinstance(p, OrientedBox):
            lows.append(p.centre[1] - p.half_extents[1])
        elif isinstance(p, Cylinder):
            lows.append(p.centre_xy[1] - p.radius)
        elif isinstance(p, Sphere):
            lows.append(p.centre[1] - p.radius)
    return min(lows) if lows else 0.0
