"""`usfnav scenes build`: the scenes it writes, their sizes, their graphs and their determinism."""

from __future__ import annotations

import subprocess

import h5py
import numpy as np
import pytest

from common.scenes.build import PRESETS, build_preset
from common.scenes.format import bfs_distances, load_scene
from common.scenes.layout import HEADING, generate_layout, state_graph
from tests.service import USFNAV, safety

THESIS_STATES = {"bathroom": 180, "bedroom": 408, "kitchen": 676, "living_room": 468}


def test_tiny_preset_is_a_valid_public_layout_dump(tiny_path):
    scene = load_scene(tiny_path)
    assert scene.num_states <= 64
    assert scene.warnings == ()
    with h5py.File(tiny_path) as f:
        assert f["observation"].shape == (scene.num_states, 300, 400, 3) and f["observation"].dtype == np.uint8
        assert f["resnet_feature"].dtype == np.float32 and f["resnet_feature"].ndim == 3
        assert f["graph"].shape == (scene.num_states, 4)
        assert f["shortest_path_distance"].shape == (scene.num_states, scene.num_states)
        for attr in ("generator", "seed", "room_type", "feature_extractor"):
            assert attr in f.attrs
        assert "resnet" not in f.attrs["feature_extractor"]  # named for what wrote it
    assert len(scene.training_goals) == 5 and len(set(scene.training_goals)) == 5


def test_same_seed_gives_identical_bytes_and_another_seed_does_not(tmp_path, tiny_path):
    again = build_preset("tiny", tmp_path / "again", seed=0, quiet=True)[0]
    assert again.read_bytes() == tiny_path.read_bytes()
    other = build_preset("tiny", tmp_path / "other", seed=1, quiet=True, size=(60, 80))[0]
    assert other.read_bytes() != tiny_path.read_bytes()
    assert load_scene(other).attrs["seed"] == 1


def test_frames_show_different_views(tiny_path):
    scene = load_scene(tiny_path)
    frames = scene.observations().reshape(scene.num_states, -1).astype(np.float32)
    assert frames.std(axis=1).min() > 5  # no blank frames
    features = scene.features[:, 0]
    gaps = np.linalg.norm(features[:, None] - features[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    assert gaps.min() > 0.1  # every state's feature differs from every other state's


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_thesis_floor_plans_have_the_thesis_state_counts(seed):
    rng = np.random.default_rng(seed)
    for spec in PRESETS["thesis"]:
        layout = generate_layout(spec.room_type, spec.locations, rng)
        graph = state_graph(layout)
        target = THESIS_STATES[spec.room_type]
        assert abs(len(graph.rotation) - target) <= 0.05 * target, (spec.room_type, len(graph.rotation))
        assert graph.rotation.tolist().count(90) * 4 == len(graph.rotation)


def test_graph_follows_the_floor_plan():
    layout = generate_layout("bedroom", 102, np.random.default_rng(3))
    graph = state_graph(layout)
    cells = {tuple(np.round(loc / 0.5).astype(int)) for loc in graph.location}
    for s, ((x, z), r) in enumerate(zip(graph.location, graph.rotation)):
        dx, dz = HEADING[int(r)]
        ahead = (round(x / 0.5) + dx, round(z / 0.5) + dz)
        assert (graph.graph[s, 0] >= 0) == (ahead in cells)
        if graph.graph[s, 0] >= 0:
            assert tuple(np.round(graph.location[graph.graph[s, 0]] / 0.5).astype(int)) == ahead
            assert graph.graph[graph.graph[s, 0], 3] == s  # backward undoes forward
        assert graph.rotation[graph.graph[s, 1]] == (r + 90) % 360
        assert graph.rotation[graph.graph[s, 2]] == (r - 90) % 360
    # free cells are clear of every blocking piece by the robot's radius
    for piece in layout.furniture:
        if not piece.blocks:
            continue
        x0, x1, z0, z1 = piece.footprint
        gap_x = np.maximum(np.maximum(x0 - graph.location[:, 0], 0), graph.location[:, 0] - x1)
        gap_z = np.maximum(np.maximum(z0 - graph.location[:, 1], 0), graph.location[:, 1] - z1)
        assert np.all(np.hypot(gap_x, gap_z) > 0.2), piece.kind
    np.testing.assert_array_equal(graph.distance, bfs_distances(graph.graph))


def test_build_command_line(tmp_path):
    result = subprocess.run(
        [
            *USFNAV,
            "scenes",
            "build",
            "--preset",
            "tiny",
            "--out",
            str(tmp_path),
            "--size",
            "60x80",
        ],
        capture_output=True,
        text=True,
        timeout=safety(15),  # renders the tiny preset: about 15 s
    )
    assert result.returncode == 0, result.stderr
    assert "built preset 'tiny'" in result.stdout
    assert "rendering tiny" in result.stderr  # the progress bar
    assert not list(tmp_path.glob("*.partial"))
    assert h5py.File(tmp_path / "tiny_living_room.h5")["observation"].shape[1:] == (60, 80, 3)
