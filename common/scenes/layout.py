"""Procedural floor plans: a room on a 0.5 m grid, its furniture, its wall landmarks and its state graph.

Everything here is geometry and numpy; :mod:`common.scenes.render` turns a :class:`Layout` into pixels.
A layout is a pure function of (room type, target size, seed), so the same seed gives the same scene.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from common.scenes.format import ROTATIONS, bfs_distances
from common.scenes.furniture import CATALOGUE, DARK, FABRICS, METAL, ROOMS, WHITE, WOODS, Draw

GRID = 0.5  # metres between neighbouring grid locations, as in AI2-THOR
ROBOT_RADIUS = 0.2  # footprint used for collision checks against furniture
ROOM_TYPES = ("bathroom", "bedroom", "kitchen", "living_room")
# Heading of rotation r in the (x, z) plane: 0 faces +z, 90 faces +x (turning right is +90, as in THOR).
HEADING = {r: (round(math.sin(math.radians(r))), round(math.cos(math.radians(r)))) for r in ROTATIONS}


@dataclasses.dataclass(frozen=True)
class Part:
    """One visual primitive, in room coordinates: x, z on the floor, y up (metres)."""

    shape: str  # "box" | "cylinder" | "sphere"
    center: tuple[float, float, float]
    half_size: tuple[float, float, float]  # box: half extents (x, z, y); cylinder: (radius, radius, half height)
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)
    material: str = ""
    emission: float = 0.0


@dataclasses.dataclass(frozen=True)
class Furniture:
    kind: str
    footprint: tuple[float, float, float, float]  # xmin, xmax, zmin, zmax; blocks the robot
    parts: tuple[Part, ...]
    blocks: bool = True


@dataclasses.dataclass(frozen=True)
class Layout:
    room_type: str
    cells_x: int
    cells_z: int
    furniture: tuple[Furniture, ...]
    landmarks: tuple[Furniture, ...]  # doors, windows, pictures: on walls, never blocking
    free: np.ndarray  # (cells_x, cells_z) bool: reachable grid cells
    palette: dict  # colours of floor, walls and ceiling, and the floor pattern

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Interior walls: xmin, xmax, zmin, zmax in metres."""
        return GRID / 2, (self.cells_x + 0.5) * GRID, GRID / 2, (self.cells_z + 0.5) * GRID


@dataclasses.dataclass(frozen=True)
class StateGraph:
    location: np.ndarray  # (N, 2) float64
    rotation: np.ndarray  # (N,) int64
    graph: np.ndarray  # (N, 4) int64
    distance: np.ndarray  # (N, N) int64


def state_graph(layout: Layout) -> StateGraph:
    """States are (free cell, heading); moves follow the grid, turns are always possible."""
    cells = np.argwhere(layout.free)  # row-major: sorted by i, then j
    index = -np.ones(layout.free.shape, dtype=np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    n_rot = len(ROTATIONS)
    state = lambda cell, r: cell * n_rot + r  # noqa: E731
    n = len(cells) * n_rot
    graph = -np.ones((n, 4), dtype=np.int64)
    location = np.repeat((cells + 1) * GRID, n_rot, axis=0).astype(np.float64)
    rotation = np.tile(np.array(ROTATIONS, dtype=np.int64), len(cells))
    for c, (i, j) in enumerate(cells):
        for r_idx, r in enumerate(ROTATIONS):
            s = state(c, r_idx)
            dx, dz = HEADING[r]
            for action, sign in ((0, 1), (3, -1)):
                ti, tj = i + sign * dx, j + sign * dz
                if 0 <= ti < layout.cells_x and 0 <= tj < layout.cells_z and index[ti, tj] >= 0:
                    graph[s, action] = state(index[ti, tj], r_idx)
            graph[s, 1] = state(c, (r_idx + 1) % n_rot)
            graph[s, 2] = state(c, (r_idx - 1) % n_rot)
    return StateGraph(location, rotation, graph, bfs_distances(graph))


def _rgba(c, a=1.0):
    return (float(c[0]), float(c[1]), float(c[2]), a)


FLOORS = {
    "bathroom": "tiles",
    "bedroom": "carpet",
    "kitchen": "tiles",
    "living_room": "wood",
}
WALL_COLOURS = [
    (0.85, 0.82, 0.75),
    (0.75, 0.8, 0.85),
    (0.82, 0.75, 0.7),
    (0.78, 0.85, 0.76),
    (0.9, 0.88, 0.84),
    (0.7, 0.7, 0.78),
]


def _place(kind: str, builder_args, u_center: float, v_wall: float, wall: str, room: tuple[float, float]) -> Furniture:
    """Put a piece with its back on `wall` ('S' z=0, 'N' z=max, 'W' x=0, 'E' x=max) or free-standing."""
    builder, w, d, rng = builder_args
    draw = Draw()
    builder(draw, w, d, rng)
    lx, lz = room
    # Local (u, v) -> room (x, z): the piece's front faces into the room.
    if wall == "S":
        tf = lambda u, v: (u_center + u, v_wall + v)  # noqa: E731
    elif wall == "N":
        tf = lambda u, v: (u_center - u, lz - v_wall - v)  # noqa: E731
    elif wall == "W":
        tf = lambda u, v: (v_wall + v, u_center - u)  # noqa: E731
    else:  # "E"
        tf = lambda u, v: (lx - v_wall - v, u_center + u)  # noqa: E731
    parts = []
    for shape, u, v, y, hu, hv, hy, colour, emission, material in draw.parts:
        x, z = tf(u, v)
        hx, hz = (hv, hu) if wall in ("W", "E") else (hu, hv)
        parts.append(
            Part(
                shape,
                (float(x), float(z), float(y)),
                (float(hx), float(hz), float(hy)),
                _rgba(colour),
                material,
                emission,
            )
        )
    (x0, z0), (x1, z1) = tf(-w / 2, 0), tf(w / 2, d)
    footprint = (min(x0, x1), max(x0, x1), min(z0, z1), max(z0, z1))
    return Furniture(kind, footprint, tuple(parts), blocks=kind != "rug")


def _overlaps(a, b, margin):
    return a[0] < b[1] + margin and b[0] < a[1] + margin and a[2] < b[3] + margin and b[2] < a[3] + margin


def _propose(
    kind: str, rng: np.random.Generator, room: tuple[float, float], door: tuple[str, float]
) -> Furniture | None:
    builder, (w0, w1), (d0, d1), on_wall = CATALOGUE[kind]
    w, d = float(rng.uniform(w0, w1)), float(rng.uniform(d0, d1))
    piece_rng = np.random.default_rng(rng.integers(2**63))
    lx, lz = room
    if on_wall:
        wall = "SNWE"[rng.integers(4)]
        length = lx if wall in "SN" else lz
        if length < w + 0.1:
            return None
        centre = float(rng.uniform(w / 2 + 0.05, length - w / 2 - 0.05))
        if wall == door[0] and abs(centre - door[1]) < w / 2 + 0.6:
            return None  # keep the doorway clear
        return _place(kind, (builder, w, d, piece_rng), centre, 0.0, wall, room)
    margin = 0.55
    turned = kind != "rug" and rng.random() < 0.5  # free-standing pieces face +z or +x
    along, across = (lz, lx) if turned else (lx, lz)
    if along < w + 2 * margin or across < d + 2 * margin:
        return None
    centre = float(rng.uniform(margin + w / 2, along - margin - w / 2))
    back = float(rng.uniform(margin, across - margin - d))
    if turned:
        return _place(kind, (builder, w, d, piece_rng), centre, back, "W", room)
    return _place(kind, (builder, w, d, piece_rng), centre, back, "S", room)


def _shifted(piece: Furniture, dx: float, dz: float) -> Furniture:
    x0, x1, z0, z1 = piece.footprint
    parts = tuple(dataclasses.replace(p, center=(p.center[0] + dx, p.center[1] + dz, p.center[2])) for p in piece.parts)
    return dataclasses.replace(piece, footprint=(x0 + dx, x1 + dx, z0 + dz, z1 + dz), parts=parts)


def _free_cells(cells_x: int, cells_z: int, pieces: list[Furniture]) -> np.ndarray:
    centres_x = (np.arange(cells_x) + 1) * GRID - GRID / 2  # room interior starts at x = 0
    centres_z = (np.arange(cells_z) + 1) * GRID - GRID / 2
    cx, cz = np.meshgrid(centres_x, centres_z, indexing="ij")
    free = np.ones((cells_x, cells_z), dtype=bool)
    for piece in pieces:
        if not piece.blocks:
            continue
        x0, x1, z0, z1 = piece.footprint
        dx = np.maximum(np.maximum(x0 - cx, 0), cx - x1)
        dz = np.maximum(np.maximum(z0 - cz, 0), cz - z1)
        free &= dx * dx + dz * dz > ROBOT_RADIUS**2
    labels, count = ndimage.label(free)  # 4-connected
    if count == 0:
        return free
    sizes = np.bincount(labels.ravel())[1:]
    return labels == (1 + int(np.argmax(sizes)))


def _wall_items(rng: np.random.Generator, room: tuple[float, float], door: tuple[str, float]) -> list[Furniture]:
    """A door, windows and pictures: they make views of different walls look different."""
    items = []
    lx, lz = room

    def on_wall(kind, wall, centre, width, y0, y1, colour, emission=0.0, material="", depth=0.03):
        return _place(
            kind,
            (lambda p, w, d, r: p.box(-w / 2, w / 2, 0, depth, y0, y1, colour, emission, material), width, depth, None),
            centre,
            -0.005,
            wall,
            room,
        )

    wall, centre = door
    wood = WOODS[rng.integers(len(WOODS))]
    items.append(on_wall("door_frame", wall, centre, 1.05, 0.0, 2.15, WHITE, depth=0.02))
    items.append(on_wall("door", wall, centre, 0.9, 0.0, 2.05, wood, depth=0.04))
    knob = Draw()
    knob.sphere(0.33, 0.07, 1.0, 0.035, METAL)
    items.append(
        _place("door_knob", (lambda p, w, d, r: p.parts.extend(knob.parts), 0.1, 0.1, None), centre, 0.0, wall, room)
    )
    walls = [w for w in "SNWE" if w != wall]
    for _ in range(int(rng.integers(1, 3))):
        w = walls[rng.integers(len(walls))]
        length = lx if w in "SN" else lz
        c = float(rng.uniform(0.7, length - 0.7))
        items.append(on_wall("window_frame", w, c, 1.1, 0.95, 2.05, WHITE, depth=0.02))
        items.append(on_wall("window", w, c, 0.95, 1.02, 1.98, (0.65, 0.82, 0.98), emission=0.9, depth=0.035))
    for k in range(int(rng.integers(3, 7))):
        w = "SNWE"[rng.integers(4)]
        length = lx if w in "SN" else lz
        width = float(rng.uniform(0.3, 0.8))
        c = float(rng.uniform(width / 2 + 0.1, length - width / 2 - 0.1))
        y0 = float(rng.uniform(1.2, 1.5))
        height = float(rng.uniform(0.3, 0.7))
        items.append(on_wall("picture_frame", w, c, width + 0.06, y0 - 0.03, y0 + height + 0.03, DARK, depth=0.02))
        items.append(on_wall("picture", w, c, width, y0, y0 + height, (1, 1, 1), material=f"picture{k}", depth=0.03))
    return items


def generate_layout(
    room_type: str, target_cells: int, rng: np.random.Generator, tolerance: float = 0.03, attempts: int = 400
) -> Layout:
    """A furnished room whose reachable area is within `tolerance` of `target_cells` grid cells."""
    if room_type not in ROOMS:
        raise ValueError(f"unknown room type {room_type!r}; choose from {', '.join(ROOM_TYPES)}")
    spec = ROOMS[room_type]
    best = None
    for _ in range(attempts):
        small = target_cells < 30
        blocked_share = 0.12 if small else rng.uniform(0.2, 0.4)
        area = target_cells / (1 - blocked_share)
        aspect = rng.uniform(1.0, 1.5)
        cells_x = max(3, int(round(math.sqrt(area * aspect))))
        cells_z = max(3, int(round(area / cells_x)))
        room = (cells_x * GRID, cells_z * GRID)
        door_wall = "SNWE"[rng.integers(4)]
        door_len = room[0] if door_wall in "SN" else room[1]
        door = (door_wall, float(rng.uniform(0.6, door_len - 0.6)))
        pieces: list[Furniture] = []
        wanted = [] if small else list(spec["required"])  # a tiny room only fits fillers
        for kind in wanted:
            for _ in range(30):
                piece = _propose(kind, rng, room, door)
                if piece and not any(
                    _overlaps(piece.footprint, p.footprint, 0.05) for p in pieces if p.blocks and piece.blocks
                ):
                    pieces.append(piece)
                    break
        free = _free_cells(cells_x, cells_z, pieces)
        for _ in range(40):  # fillers shrink the free area towards the target
            if free.sum() <= target_cells * (1 + tolerance):
                break
            kind = spec["fillers"][rng.integers(len(spec["fillers"]))]
            piece = _propose(kind, rng, room, door)
            if piece is None or any(_overlaps(piece.footprint, p.footprint, 0.05) for p in pieces if p.blocks):
                continue
            trial = _free_cells(cells_x, cells_z, pieces + [piece])
            if trial.sum() >= target_cells * (1 - tolerance):
                pieces.append(piece)
                free = trial
        error = abs(int(free.sum()) - target_cells) / target_cells
        if best is None or error < best[0]:
            best = (error, cells_x, cells_z, pieces, free, door)
        if error <= tolerance:
            break
    error, cells_x, cells_z, pieces, free, door = best
    if error > max(tolerance, 0.05):
        raise RuntimeError(f"could not fit a {room_type} of {target_cells} free cells within 5% (best {error:.1%})")
    room = (cells_x * GRID, cells_z * GRID)
    palette = {
        "floor": FLOORS[room_type],
        "floor_colour": tuple(float(c) for c in WOODS[rng.integers(len(WOODS))])
        if FLOORS[room_type] == "wood"
        else tuple(float(c) for c in WALL_COLOURS[rng.integers(len(WALL_COLOURS))])
        if FLOORS[room_type] == "tiles"
        else tuple(float(c) for c in FABRICS[rng.integers(len(FABRICS))]),
        "walls": [tuple(float(c) for c in WALL_COLOURS[rng.integers(len(WALL_COLOURS))]) for _ in range(4)],
        "pictures": [tuple(float(c) for c in rng.uniform(0, 1, 6)) for _ in range(8)],
        "picture_patterns": [("checker", "gradient")[int(rng.integers(2))] for _ in range(8)],
        "wall_texture_seed": int(rng.integers(2**31)),
    }
    # Pieces were placed with the room's corner at the origin; shifting by half a cell puts grid
    # locations on multiples of 0.5 m, like the public dumps (e.g. location [0.5, 3.5]).
    offset = GRID / 2
    pieces = [_shifted(p, offset, offset) for p in pieces]
    landmarks = [_shifted(p, offset, offset) for p in _wall_items(rng, room, door)]
    return Layout(room_type, cells_x, cells_z, tuple(pieces), tuple(landmarks), free, palette)
