"""What a scene holds, for people: the summary `usfnav scenes info` prints and the contact sheet of
first-person frames `usfnav scenes preview` saves."""

from __future__ import annotations

import numpy as np
from PIL import Image

from common.scenes.format import ROTATIONS, Scene


def describe(scene: Scene) -> list[str]:
    """The lines `usfnav scenes info` prints for one scene."""
    n = scene.num_states
    x, z = scene.location[:, 0], scene.location[:, 1]
    locations = len(np.unique(scene.location, axis=0))
    rotations = sorted(set(scene.rotation.tolist()))
    moves = scene.graph >= 0
    reachable = scene.distance >= 0
    off_diagonal = n * n - n
    reachable_pairs = (reachable.sum() - n) / off_diagonal if off_diagonal else 1.0
    lines = [
        f"{scene.path}",
        f"  name              {scene.name}" + (f" ({scene.attrs['room_type']})" if "room_type" in scene.attrs else ""),
        f"  states            {n} ({locations} locations x {len(rotations)} rotations)",
        f"  location extent   x {x.min():.2f} .. {x.max():.2f} m, z {z.min():.2f} .. {z.max():.2f} m",
        f"  rotations         {', '.join(str(r) for r in rotations)} degrees"
        + ("" if set(rotations) == set(ROTATIONS) else f" (missing {sorted(set(ROTATIONS) - set(rotations))})"),
        f"  features          {tuple(scene.features.shape)} float32, extractor: {scene.feature_extractor}"
        + (
            ""
            if "feature_extractor" in scene.attrs
            else " (no attribute; public dumps hold ImageNet ResNet-50 features)"
        ),
        f"  graph             {int(moves.sum())} of {moves.size} moves possible ({1 - moves.mean():.0%} blocked)",
        f"  reachability      {reachable_pairs:.1%} of ordered state pairs; longest shortest path "
        f"{int(scene.distance.max())} steps",
        "  training goals    "
        f"{' '.join(str(g) for g in scene.training_goals) if scene.training_goals else 'none stored'}",
        f"  content hash      {scene.content_hash}",
    ]
    if "generator" in scene.attrs:
        lines.append(f"  generator         {scene.attrs['generator']}, seed {scene.attrs.get('seed')}")
    lines += [f"  warning           {w}" for w in scene.warnings]
    return lines


def contact_sheet(scene: Scene, count: int = 8, width: int = 200, columns: int = 4) -> tuple[Image.Image, list[int]]:
    """First-person frames of `count` evenly spread locations, each `width` pixels wide, and their states.
    The headings cycle from one location to the next, so the sheet shows several walls of the room."""
    cells = np.unique(scene.location, axis=0)
    picks = []
    for k, cell in enumerate(cells[np.linspace(0, len(cells) - 1, count).astype(int)]):
        here = np.flatnonzero((scene.location == cell).all(axis=1))
        picks.append(int(here[k % len(here)]))
    tiles = [
        Image.fromarray(f).resize((width, width * f.shape[0] // f.shape[1]), Image.Resampling.LANCZOS)
        for f in scene.observations(picks)
    ]
    columns = min(columns, len(tiles))
    rows = -(-len(tiles) // columns)
    sheet = Image.new("RGB", (columns * tiles[0].width, rows * tiles[0].height))
    for i, tile in enumerate(tiles):
        sheet.paste(tile, ((i % columns) * tile.width, (i // columns) * tile.height))
    return sheet, picks
