"""The furniture catalogue: what each room type holds, and a builder per kind of piece.

Each builder draws a piece in its own frame (u across its width, v from its back at v = 0 to its front at
v = depth) on a `Draw`; :func:`common.scenes.layout.generate_layout` places the pieces in a room and turns
that frame into room coordinates.
"""

from __future__ import annotations

import numpy as np

WOODS = [(0.55, 0.38, 0.24), (0.42, 0.28, 0.18), (0.68, 0.52, 0.34), (0.30, 0.22, 0.16), (0.80, 0.70, 0.55)]
FABRICS = [(0.25, 0.35, 0.6), (0.6, 0.2, 0.2), (0.3, 0.5, 0.3), (0.55, 0.55, 0.5), (0.7, 0.55, 0.2), (0.45, 0.3, 0.5)]
WHITE = (0.93, 0.93, 0.9)
DARK = (0.12, 0.12, 0.13)
METAL = (0.7, 0.72, 0.75)


class Draw:
    """Collects boxes in a piece's local frame: u in [-w/2, w/2], v in [0, d], y up."""

    def __init__(self):
        self.parts: list[tuple] = []

    def box(self, u0, u1, v0, v1, y0, y1, colour, emission=0.0, material=""):
        self.parts.append(
            (
                "box",
                (u0 + u1) / 2,
                (v0 + v1) / 2,
                (y0 + y1) / 2,
                (u1 - u0) / 2,
                (v1 - v0) / 2,
                (y1 - y0) / 2,
                colour,
                emission,
                material,
            )
        )

    def cylinder(self, u, v, radius, y0, y1, colour, emission=0.0):
        self.parts.append(("cylinder", u, v, (y0 + y1) / 2, radius, radius, (y1 - y0) / 2, colour, emission, ""))

    def sphere(self, u, v, y, radius, colour, emission=0.0):
        self.parts.append(("sphere", u, v, y, radius, radius, radius, colour, emission, ""))

    def legs(self, w, d, height, thickness, colour, inset=0.04):
        for u in (-w / 2 + inset, w / 2 - inset - thickness):
            for v in (inset, d - inset - thickness):
                self.box(u, u + thickness, v, v + thickness, 0, height, colour)


def _bed(p: Draw, w, d, rng):
    wood, fabric = WOODS[rng.integers(len(WOODS))], FABRICS[rng.integers(len(FABRICS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.35, wood)
    p.box(-w / 2, w / 2, 0, 0.08, 0, 1.05, wood)  # headboard against the wall
    p.box(-w / 2 + 0.04, w / 2 - 0.04, 0.08, d - 0.02, 0.35, 0.55, WHITE)
    p.box(-w / 2 + 0.02, w / 2 - 0.02, 0.7, d, 0.35, 0.58, fabric)  # blanket
    for u in (-w / 4,) if w < 1.2 else (-w / 4, w / 4):
        p.box(u - 0.3, u + 0.3, 0.12, 0.5, 0.55, 0.68, WHITE)


def _nightstand(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.55, wood)
    p.box(-w / 2 + 0.03, w / 2 - 0.03, d - 0.01, d, 0.3, 0.32, DARK)
    p.cylinder(0, d / 2, 0.06, 0.55, 0.85, METAL)
    p.sphere(0, d / 2, 0.92, 0.12, (1.0, 0.9, 0.6), emission=0.6)


def _wardrobe(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 2.0, wood)
    shade = tuple(min(1.0, c * 1.15) for c in wood)
    p.box(-w / 2 + 0.03, -0.01, d, d + 0.01, 0.05, 1.95, shade)
    p.box(0.01, w / 2 - 0.03, d, d + 0.01, 0.05, 1.95, shade)
    for u in (-0.05, 0.05):
        p.box(u - 0.01, u + 0.01, d + 0.01, d + 0.03, 0.9, 1.2, METAL)


def _desk(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0.72, 0.76, wood)
    p.legs(w, d, 0.72, 0.05, wood)
    p.box(-0.3, 0.3, 0.05, 0.1, 0.9, 1.25, DARK)  # monitor
    p.box(-0.28, 0.28, 0.1, 0.101, 0.92, 1.23, (0.2, 0.35, 0.55), emission=0.4)
    p.box(-0.04, 0.04, 0.05, 0.15, 0.76, 0.9, DARK)
    p.box(-0.22, 0.22, d + 0.05, d + 0.45, 0.42, 0.47, FABRICS[rng.integers(len(FABRICS))])  # chair
    p.box(-0.22, 0.22, d + 0.41, d + 0.45, 0.47, 0.95, FABRICS[rng.integers(len(FABRICS))])


def _dresser(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.9, wood)
    for y in (0.25, 0.5, 0.75):
        p.box(-w / 2 + 0.03, w / 2 - 0.03, d, d + 0.01, y - 0.01, y + 0.01, DARK)
    p.cylinder(w / 4, d / 2, 0.08, 0.9, 1.1, FABRICS[rng.integers(len(FABRICS))])


def _bathtub(p: Draw, w, d, rng):
    p.box(-w / 2, w / 2, 0, d, 0, 0.55, WHITE)
    p.box(-w / 2 + 0.07, w / 2 - 0.07, 0.07, d - 0.07, 0.5, 0.56, (0.55, 0.75, 0.85))
    p.cylinder(-w / 2 + 0.15, 0.05, 0.03, 0.55, 0.9, METAL)


def _toilet(p: Draw, w, d, rng):
    p.box(-w / 2, w / 2, 0, 0.2, 0.35, 0.8, WHITE)  # tank
    p.cylinder(0, 0.4, min(w, d) / 2 - 0.02, 0, 0.4, WHITE)
    p.cylinder(0, 0.4, min(w, d) / 2 - 0.05, 0.4, 0.43, (0.85, 0.85, 0.82))


def _sink(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.82, wood)
    p.box(-w / 2, w / 2, 0, d, 0.82, 0.86, WHITE)
    p.box(-0.2, 0.2, 0.12, d - 0.08, 0.86, 0.9, (0.8, 0.85, 0.88))
    p.cylinder(0, 0.06, 0.02, 0.86, 1.05, METAL)
    p.box(-w / 2 + 0.05, w / 2 - 0.05, 0.0, 0.02, 1.1, 1.8, (0.78, 0.85, 0.9), emission=0.25)  # mirror


def _cabinet(p: Draw, w, d, rng):
    colour = FABRICS[rng.integers(len(FABRICS))]
    p.box(-w / 2, w / 2, 0, d, 0, 1.4, colour)
    for y in (0.45, 0.9):
        p.box(-w / 2 + 0.02, w / 2 - 0.02, d, d + 0.01, y, y + 0.02, WHITE)
    p.box(-w / 2 + 0.05, -w / 2 + 0.2, 0.05, 0.2, 1.4, 1.6, WHITE)  # towels
    p.box(-w / 2 + 0.22, -w / 2 + 0.37, 0.05, 0.2, 1.4, 1.55, FABRICS[rng.integers(len(FABRICS))])


def _counter(p: Draw, w, d, rng):
    colour = WOODS[rng.integers(len(WOODS))]
    top = (0.25, 0.25, 0.27) if rng.random() < 0.5 else (0.85, 0.84, 0.8)
    p.box(-w / 2, w / 2, 0, d, 0, 0.88, colour)
    p.box(-w / 2, w / 2, 0, d + 0.02, 0.88, 0.92, top)
    n = max(1, int(w / 0.5))
    for k in range(n):
        u0 = -w / 2 + k * w / n
        p.box(u0 + 0.02, u0 + w / n - 0.02, d, d + 0.01, 0.1, 0.8, tuple(min(1.0, c * 1.2) for c in colour))
    p.box(-w / 2, w / 2, 0, 0.35, 1.45, 2.1, colour)  # wall cupboards
    if w >= 1.0:
        p.box(-0.25, 0.25, 0.1, 0.45, 0.91, 0.93, METAL)  # sink
        p.cylinder(0, 0.08, 0.02, 0.92, 1.15, METAL)


def _stove(p: Draw, w, d, rng):
    p.box(-w / 2, w / 2, 0, d, 0, 0.9, METAL)
    p.box(-w / 2, w / 2, 0, d, 0.9, 0.92, DARK)
    for u in (-w / 4, w / 4):
        for v in (d / 3, 2 * d / 3):
            p.cylinder(u, v, 0.08, 0.92, 0.93, (0.35, 0.1, 0.05))
    p.box(-w / 2 + 0.05, w / 2 - 0.05, d, d + 0.01, 0.2, 0.7, (0.15, 0.15, 0.15))


def _fridge(p: Draw, w, d, rng):
    colour = METAL if rng.random() < 0.5 else WHITE
    p.box(-w / 2, w / 2, 0, d, 0, 1.85, colour)
    p.box(-w / 2, w / 2, d, d + 0.01, 1.2, 1.22, DARK)
    p.box(w / 2 - 0.1, w / 2 - 0.07, d + 0.01, d + 0.05, 0.7, 1.1, DARK)
    p.box(w / 2 - 0.1, w / 2 - 0.07, d + 0.01, d + 0.05, 1.3, 1.6, DARK)
    for _ in range(int(rng.integers(2, 5))):  # magnets and notes make the fridge a landmark
        u = -w / 2 + 0.1 + rng.random() * (w - 0.3)
        y = 1.3 + rng.random() * 0.45
        p.box(u, u + 0.1, d + 0.01, d + 0.015, y, y + 0.12, FABRICS[rng.integers(len(FABRICS))])


def _table(p: Draw, w, d, rng, chairs=True):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0.72, 0.76, wood)
    p.legs(w, d, 0.72, 0.06, wood)
    if chairs:
        seat = FABRICS[rng.integers(len(FABRICS))]
        for u in np.linspace(-w / 2 + 0.3, w / 2 - 0.3, max(1, int(w / 0.6))):
            for v0, v1, back in ((-0.35, -0.05, -0.35), (d + 0.05, d + 0.35, d + 0.31)):
                p.box(u - 0.2, u + 0.2, v0, v1, 0.44, 0.48, seat)
                p.box(u - 0.2, u + 0.2, back, back + 0.04, 0.48, 0.95, wood)
    p.cylinder(0, d / 2, 0.07, 0.76, 0.95, FABRICS[rng.integers(len(FABRICS))])  # vase


def _island(p: Draw, w, d, rng):
    colour = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.9, colour)
    p.box(-w / 2 - 0.03, w / 2 + 0.03, -0.03, d + 0.03, 0.9, 0.94, (0.85, 0.84, 0.8))
    p.sphere(-w / 4, d / 2, 1.0, 0.07, (0.9, 0.5, 0.1))
    p.sphere(-w / 4 + 0.12, d / 2 + 0.05, 1.0, 0.07, (0.8, 0.1, 0.1))


def _sofa(p: Draw, w, d, rng):
    fabric = FABRICS[rng.integers(len(FABRICS))]
    darker = tuple(c * 0.8 for c in fabric)
    p.box(-w / 2, w / 2, 0, d, 0.1, 0.45, fabric)
    p.box(-w / 2, w / 2, 0, 0.25, 0.45, 0.9, darker)
    p.box(-w / 2, -w / 2 + 0.18, 0, d, 0.45, 0.65, darker)
    p.box(w / 2 - 0.18, w / 2, 0, d, 0.45, 0.65, darker)
    for k in range(int(rng.integers(1, 3))):
        u = -w / 2 + 0.35 + k * 0.5
        p.box(u, u + 0.35, 0.25, 0.4, 0.45, 0.8, FABRICS[rng.integers(len(FABRICS))])


def _armchair(p: Draw, w, d, rng):
    _sofa(p, w, d, rng)


def _coffee_table(p: Draw, w, d, rng):
    _table(p, w, d, rng, chairs=False)


def _low_table(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0.4, 0.45, wood)
    p.legs(w, d, 0.4, 0.05, wood)
    p.box(-0.15, 0.1, d / 2 - 0.1, d / 2 + 0.1, 0.45, 0.5, FABRICS[rng.integers(len(FABRICS))])


def _tv(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, d, 0, 0.5, wood)
    p.box(-w / 2 + 0.1, w / 2 - 0.1, 0.02, 0.08, 0.7, 1.35, DARK)
    hue = rng.random(3) * 0.5 + 0.2
    p.box(-w / 2 + 0.13, w / 2 - 0.13, 0.08, 0.081, 0.73, 1.32, tuple(hue), emission=0.7)


def _bookshelf(p: Draw, w, d, rng):
    wood = WOODS[rng.integers(len(WOODS))]
    p.box(-w / 2, w / 2, 0, 0.02, 0, 1.9, wood)
    p.box(-w / 2, -w / 2 + 0.03, 0, d, 0, 1.9, wood)
    p.box(w / 2 - 0.03, w / 2, 0, d, 0, 1.9, wood)
    for y in (0.0, 0.45, 0.9, 1.35, 1.87):
        p.box(-w / 2, w / 2, 0, d, y, y + 0.03, wood)
    for y in (0.03, 0.48, 0.93, 1.38):
        u = -w / 2 + 0.04
        while u < w / 2 - 0.1:
            t = 0.03 + rng.random() * 0.05
            h = 0.25 + rng.random() * 0.14
            p.box(u, u + t, 0.03, d - 0.03, y, y + h, tuple(rng.random(3) * 0.8 + 0.1))
            u += t + 0.005


def _plant(p: Draw, w, d, rng):
    p.cylinder(0, d / 2, 0.14, 0, 0.3, (0.6, 0.3, 0.2))
    green = (0.1 + rng.random() * 0.2, 0.4 + rng.random() * 0.3, 0.1 + rng.random() * 0.15)
    p.sphere(0, d / 2, 0.55 + rng.random() * 0.3, 0.22, green)
    p.sphere(0.06, d / 2 + 0.05, 0.8 + rng.random() * 0.3, 0.16, green)


def _bin(p: Draw, w, d, rng):
    p.cylinder(0, d / 2, 0.15, 0, 0.45, FABRICS[rng.integers(len(FABRICS))])


def _rug(p: Draw, w, d, rng):
    p.box(-w / 2, w / 2, 0, d, 0.0, 0.012, FABRICS[rng.integers(len(FABRICS))])
    p.box(
        -w / 2 + 0.15,
        w / 2 - 0.15,
        0.15,
        d - 0.15,
        0.012,
        0.014,
        tuple(c * 0.7 for c in FABRICS[rng.integers(len(FABRICS))]),
    )


# kind -> (builder, width range, depth range, against a wall?)
CATALOGUE = {
    "bed": (_bed, (1.4, 1.8), (1.9, 2.1), True),
    "single_bed": (_bed, (0.9, 1.0), (1.9, 2.0), True),
    "nightstand": (_nightstand, (0.4, 0.5), (0.35, 0.45), True),
    "wardrobe": (_wardrobe, (1.0, 1.6), (0.55, 0.65), True),
    "desk": (_desk, (1.0, 1.4), (0.55, 0.7), True),
    "dresser": (_dresser, (0.9, 1.3), (0.45, 0.55), True),
    "bathtub": (_bathtub, (1.5, 1.7), (0.7, 0.8), True),
    "toilet": (_toilet, (0.4, 0.45), (0.6, 0.7), True),
    "sink": (_sink, (0.6, 1.0), (0.45, 0.55), True),
    "cabinet": (_cabinet, (0.5, 0.8), (0.35, 0.45), True),
    "counter": (_counter, (1.5, 2.6), (0.6, 0.65), True),
    "stove": (_stove, (0.6, 0.75), (0.6, 0.65), True),
    "fridge": (_fridge, (0.7, 0.9), (0.65, 0.75), True),
    "dining_table": (_table, (1.2, 1.6), (0.8, 0.9), False),
    "island": (_island, (1.4, 2.0), (0.8, 1.0), False),
    "sofa": (_sofa, (1.8, 2.3), (0.85, 0.95), True),
    "armchair": (_armchair, (0.8, 0.9), (0.8, 0.9), False),
    "coffee_table": (_coffee_table, (0.9, 1.2), (0.5, 0.65), False),
    "low_table": (_low_table, (0.5, 0.7), (0.5, 0.7), False),
    "tv_stand": (_tv, (1.2, 1.8), (0.4, 0.5), True),
    "bookshelf": (_bookshelf, (0.8, 1.2), (0.3, 0.38), True),
    "plant": (_plant, (0.35, 0.4), (0.35, 0.4), False),
    "bin": (_bin, (0.3, 0.32), (0.3, 0.32), False),
    "rug": (_rug, (1.6, 2.4), (1.2, 1.8), False),
}

# What each room type holds: required pieces first, then fillers used to tune the free area.
ROOMS = {
    "bathroom": {"required": ["bathtub", "toilet", "sink", "cabinet"], "fillers": ["bin", "plant", "cabinet"]},
    "bedroom": {
        "required": ["bed", "nightstand", "nightstand", "wardrobe", "desk", "rug"],
        "fillers": ["dresser", "plant", "bookshelf", "armchair", "bin"],
    },
    "kitchen": {
        "required": ["counter", "counter", "stove", "fridge", "island", "dining_table"],
        "fillers": ["bin", "plant", "cabinet", "counter"],
    },
    "living_room": {
        "required": ["sofa", "coffee_table", "tv_stand", "armchair", "bookshelf", "rug"],
        "fillers": ["plant", "armchair", "low_table", "bookshelf", "bin"],
    },
}
