"""Reading dumps in the public layout, and one clear line for every class of broken file."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from common.scenes.format import SceneFormatError, load_scene
from tests.conftest import public_layout_arrays, write_dump
from tests.service import usfnav


def test_public_layout_loads_unchanged(public_dump, public_arrays):
    scene = load_scene(public_dump)
    n = len(public_arrays["rotation"])
    assert scene.num_states == n
    assert scene.features.shape == (n, 10, 2048) and scene.features.dtype == np.float32
    np.testing.assert_array_equal(scene.graph, public_arrays["graph"])
    # 1000 is read as unreachable, like -1
    assert (public_arrays["shortest_path_distance"] == 1000).any()
    assert set(np.unique(scene.distance[scene.distance < 0])) == {-1}
    assert scene.warnings == ()  # a consistent dump raises no warnings


def test_two_dimensional_features_are_accepted(tmp_path, public_arrays):
    arrays = dict(public_arrays, resnet_feature=public_arrays["resnet_feature"][:, 0, :])
    scene = load_scene(write_dump(tmp_path / "flat.h5", arrays))
    assert scene.features.shape == (len(arrays["rotation"]), 1, 2048)
    np.testing.assert_array_equal(scene.features[:, 0], public_arrays["resnet_feature"][:, 0])


def test_reference_training_goals_are_known_for_real_scene_names(tmp_path, public_arrays):
    assert (
        load_scene(write_dump(tmp_path / "bathroom_02.h5", public_arrays)).training_goals == ()
    )  # 48 states: not the real one
    real_sized = public_layout_arrays(cells=[(x, z) for x in range(9) for z in range(5)], frame=(3, 4))  # 180 states
    scene = load_scene(write_dump(tmp_path / "bathroom_02.h5", real_sized))
    assert scene.num_states == 180
    assert scene.training_goals == (26, 37, 43, 53, 69)


def test_asymmetric_reachability_is_a_warning_not_an_error(tmp_path, public_arrays):
    graph = public_arrays["graph"].copy()
    blocked_back = np.argwhere(graph[:, 0] >= 0)[0, 0]
    graph[graph[blocked_back, 0], 3] = -1  # forward works, but backward from there does not return
    scene = load_scene(write_dump(tmp_path / "odd.h5", dict(public_arrays, graph=graph)))
    assert any("asymmetric reachability" in w for w in scene.warnings)
    result = usfnav("scenes", "info", str(tmp_path / "odd.h5"))
    assert result.returncode == 0
    assert "warning" in result.stdout and "asymmetric" in result.stdout


def _float_graph(a):
    return dict(a, graph=a["graph"] + 0.5)


def _rotation_45(a):
    rotation = a["rotation"].copy()
    rotation[3] = 45
    return dict(a, rotation=rotation)


def _graph_out_of_range(a):
    graph = a["graph"].copy()
    graph[0, 0] = len(graph)
    return dict(a, graph=graph)


def _graph_below_minus_one(a):
    graph = a["graph"].copy()
    graph[2, 1] = -2
    return dict(a, graph=graph)


def _nan_features(a):
    feats = a["resnet_feature"].copy()
    feats[1, 0, 5] = np.nan
    return dict(a, resnet_feature=feats)


def _bad_spd_value(a):
    spd = a["shortest_path_distance"].copy()
    spd[0, 1] = -7
    return dict(a, shortest_path_distance=spd)


BROKEN = {
    "missing graph": (lambda a: a, ("graph",), "graph", "no such key"),
    "missing features": (lambda a: a, ("resnet_feature",), "resnet_feature", "no such key"),
    "graph of 3 columns": (lambda a: dict(a, graph=a["graph"][:, :3]), (), "graph", "shape (N, 4)"),
    "graph index too large": (_graph_out_of_range, (), "graph", "state ids in [-1,"),
    "graph index below -1": (_graph_below_minus_one, (), "graph", "entry -2"),
    "graph of fractions": (_float_graph, (), "graph", "non-integer"),
    "spd not square": (
        lambda a: dict(a, shortest_path_distance=a["shortest_path_distance"][:, :-1]),
        (),
        "shortest_path_distance",
        "shape (",
    ),
    "spd negative steps": (_bad_spd_value, (), "shortest_path_distance", "entry -7"),
    "rotation of 45": (_rotation_45, (), "rotation", "{0, 90, 180, 270}"),
    "location of 3 columns": (lambda a: dict(a, location=np.zeros((len(a["rotation"]), 3))), (), "location", "shape ("),
    "features 4-d": (
        lambda a: dict(a, resnet_feature=a["resnet_feature"][..., None]),
        (),
        "resnet_feature",
        "K, D) or (",
    ),
    "features integer": (
        lambda a: dict(a, resnet_feature=a["resnet_feature"].astype(np.int32)),
        (),
        "resnet_feature",
        "float dtype",
    ),
    "features NaN": (_nan_features, (), "resnet_feature", "finite"),
    "features of another N": (
        lambda a: dict(a, resnet_feature=a["resnet_feature"][:-1]),
        (),
        "resnet_feature",
        "shape (",
    ),
    "observation float": (
        lambda a: dict(a, observation=a["observation"][:, :8, :8].astype(np.float32)),
        (),
        "observation",
        "uint8",
    ),
    "observation grey": (lambda a: dict(a, observation=a["observation"][..., 0]), (), "observation", ", H, W, 3)"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_each_broken_file_gets_one_clear_line(tmp_path, public_arrays, case):
    mutate, drop, key, hint = BROKEN[case]
    path = write_dump(tmp_path / "broken.h5", mutate(public_arrays), drop)
    with pytest.raises(SceneFormatError) as err:
        load_scene(path)
    assert err.value.key == key
    result = usfnav("scenes", "info", str(path))
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert str(path) in lines[0] and f"'{key}'" in lines[0] and "expected" in lines[0] and hint in lines[0]


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "notes.h5"
    path.write_text("not hdf5")
    result = usfnav("scenes", "info", str(path))
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert str(path) in result.stderr and "HDF5" in result.stderr


def test_missing_file_and_good_files_in_one_call(tmp_path, public_dump):
    result = usfnav("scenes", "info", str(public_dump), str(tmp_path / "absent.h5"))
    assert result.returncode == 1
    assert f"states            {h5py.File(public_dump)['graph'].shape[0]}" in result.stdout
    assert "absent.h5" in result.stderr and "no such file" in result.stderr


def test_noise_in_a_generated_scenes_compressed_frames_is_caught_when_they_are_read(tiny_path, tmp_path):
    damaged = tmp_path / tiny_path.name
    damaged.write_bytes(tiny_path.read_bytes())
    with h5py.File(damaged, "r") as f:
        chunk = f["observation"].id.get_chunk_info(3)  # state 3's frame, as stored: compressed, checksummed
    with open(damaged, "r+b") as f:
        f.seek(chunk.byte_offset + chunk.size // 2)
        f.write(bytes(16))
    scene = load_scene(damaged)
    assert scene.observations([2]).shape[0] == 1  # the other frames still read
    with pytest.raises(SceneFormatError, match="observation.*damaged data"):
        scene.observations([3])
