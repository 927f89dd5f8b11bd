"""The AI2-THOR scene-dump format: one HDF5 row per (grid location, heading) state.

Real dumps from Zhu et al. and files written by ``usfnav scenes build`` share this layout, so every
loader in the project goes through :func:`load_scene`. Validation is strict about what would break the
environment (keys, shapes, dtypes, index ranges) and lenient about oddities that real dumps are known
to have, which it reports as warnings.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np

from common.logs import one_line

ROTATIONS = (0, 90, 180, 270)
NUM_ACTIONS = 4  # 0 forward, 1 rotate right, 2 rotate left, 3 backward
ACTION_NAMES = ("MoveForward", "RotateRight", "RotateLeft", "MoveBackward")
# Some public dumps mark unreachable pairs with 1000 instead of -1.
UNREACHABLE_CODES = (-1, 1000)

# Training goals the reference code ran with (docs/scenes.md); used for real dumps, which carry none.
REFERENCE_TRAINING_GOALS = {
    ("bathroom_02", 180): (26, 37, 43, 53, 69),
    ("bedroom_04", 408): (134, 264, 320, 384, 387),
    ("kitchen_02", 676): (90, 136, 157, 207, 329),
    ("living_room_08", 468): (92, 135, 193, 228, 254),
}


class SceneFormatError(ValueError):
    """A scene file that cannot be used. ``str()`` is the one line a user sees."""

    def __init__(self, path: str | Path, key: str, expected: str, found: str):
        self.path, self.key, self.expected, self.found = str(path), key, expected, found
        super().__init__(f"{path}: key '{key}': expected {expected}, found {found}")


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene held in memory (observations stay on disk unless asked for)."""

    path: Path
    name: str
    location: np.ndarray  # (N, 2) float64, x and z in metres
    rotation: np.ndarray  # (N,) int64 degrees
    graph: np.ndarray  # (N, 4) int64, -1 = blocked
    distance: np.ndarray  # (N, N) int64, -1 = unreachable (1000 codes normalised to -1)
    features: np.ndarray  # (N, K, D) float32; (N, D) dumps are given K = 1
    training_goals: tuple[int, ...]
    attrs: dict
    warnings: tuple[str, ...]
    content_hash: str  # sha256 over the arrays that define behaviour; names the scene on the wire

    @property
    def num_states(self) -> int:
        return int(self.graph.shape[0])

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[-1])

    @property
    def feature_extractor(self) -> str:
        return str(self.attrs.get("feature_extractor", "unknown"))

    def grey_frames(self, side: int = 110) -> np.ndarray:
        """(N, side*side) float32 grey frames in [0, 1]: the CNN agents' input, preprocessed like the reference."""
        from PIL import Image

        frames = self.observations()
        out = np.empty((len(frames), side * side), dtype=np.float32)
        for i, frame in enumerate(frames):
            grey = Image.fromarray(frame).convert("L").resize((side, side), Image.Resampling.BILINEAR)
            out[i] = np.asarray(grey, dtype=np.float32).ravel() / 255.0
        return out

    def observations(self, ids: Iterable[int] | None = None) -> np.ndarray:
        """Read first-person RGB frames (all, or the given state ids) from the file."""
        with h5py.File(self.path, "r") as f:
            if "observation" not in f:
                raise SceneFormatError(self.path, "observation", "(N, H, W, 3) uint8", "no such key")
            obs = f["observation"]
            try:
                if ids is None:
                    return obs[()]
                unique, inverse = np.unique(np.asarray(list(ids), dtype=np.int64), return_inverse=True)
                return obs[unique][inverse]  # h5py reads increasing indices only
            except OSError as exc:  # the frame's checksum (fletcher32) or its decompression failed
                found = f"damaged data ({one_line(str(exc), 80)}); build or copy the scene again"
                raise SceneFormatError(self.path, "observation", "readable frames", found) from None


def _shape(ds) -> str:
    return f"shape {tuple(ds.shape)} {ds.dtype}"


def _require(f: h5py.File, path: Path, key: str, expected: str) -> h5py.Dataset:
    if key not in f:
        raise SceneFormatError(path, key, expected, "no such key")
    ds = f[key]
    if not isinstance(ds, h5py.Dataset):
        raise SceneFormatError(path, key, expected, "a group, not a dataset")
    return ds


def _integer_array(path: Path, key: str, ds: h5py.Dataset, expected: str) -> np.ndarray:
    """Integer-valued arrays: real dumps may store them as floats, so accept integral floats."""
    data = ds[()]
    if np.issubdtype(data.dtype, np.integer):
        return data.astype(np.int64)
    if np.issubdtype(data.dtype, np.floating) and np.all(np.isfinite(data)) and np.all(data == np.round(data)):
        return data.astype(np.int64)
    raise SceneFormatError(path, key, expected, f"non-integer values ({_shape(ds)})")


def content_hash(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        digest.update(str((a.dtype.str, a.shape)).encode())
        digest.update(a.tobytes())
    return digest.hexdigest()[:16]


def bfs_distances(graph: np.ndarray) -> np.ndarray:
    """All-pairs step counts over the state graph (-1 where unreachable)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import shortest_path

    n = graph.shape[0]
    src, act = np.nonzero(graph >= 0)
    dst = graph[src, act]
    keep = src != dst  # a self-loop is no move
    adjacency = csr_matrix((np.ones(keep.sum()), (src[keep], dst[keep])), shape=(n, n))
    dist = shortest_path(adjacency, method="D", directed=True, unweighted=True)
    return np.where(np.isinf(dist), -1, dist).astype(np.int64)


def _oddities(graph: np.ndarray, distance: np.ndarray, location: np.ndarray, rotation: np.ndarray) -> list[str]:
    """Things real dumps may contain that the environment tolerates but a user should know about."""
    found = []
    n = graph.shape[0]
    src, act = np.nonzero(graph >= 0)
    dst = graph[src, act]
    back = graph[dst, NUM_ACTIONS - 1 - act]
    asymmetric = int(np.count_nonzero(back != src))
    if asymmetric:
        found.append(f"asymmetric reachability: {asymmetric} moves cannot be undone by the reverse action")
    if np.any(dst == src):
        found.append(f"{int(np.count_nonzero(dst == src))} moves lead back to the same state")
    stuck = np.flatnonzero((graph < 0).all(axis=1))
    if len(stuck):
        found.append(f"{len(stuck)} states have no possible move (first: {int(stuck[0])})")
    if np.any(np.diagonal(distance) != 0):
        found.append("shortest_path_distance has non-zero entries on its diagonal")
    bfs = bfs_distances(graph)
    mismatched = int(np.count_nonzero(bfs != distance))
    if mismatched:
        found.append(f"shortest_path_distance disagrees with a BFS over graph in {mismatched} of {n * n} entries")
    pose = np.round(location * 1000).astype(np.int64)
    keys = np.concatenate([pose, rotation[:, None]], axis=1)
    duplicates = n - len(np.unique(keys, axis=0))
    if duplicates:
        found.append(f"{duplicates} states repeat another state's location and rotation")
    return found


def load_scene(path: str | Path, *, check_consistency: bool = True) -> Scene:
    """Open and validate a scene dump. Raises :class:`SceneFormatError` for anything unusable.

    ``check_consistency`` also runs the slower checks (BFS against the stored distances, reverse moves)
    that only produce warnings.
    """
    path = Path(path)
    if not path.exists():
        raise SceneFormatError(path, "(file)", "an HDF5 scene dump", "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise SceneFormatError(
            path, "(file)", "an HDF5 scene dump", f"unreadable file ({exc.__class__.__name__})"
        ) from None
    with f:
        graph_ds = _require(f, path, "graph", "(N, 4) integers")
        if graph_ds.ndim != 2 or graph_ds.shape[1] != NUM_ACTIONS or graph_ds.shape[0] == 0:
            raise SceneFormatError(path, "graph", "shape (N, 4) with N > 0", _shape(graph_ds))
        graph = _integer_array(path, "graph", graph_ds, "(N, 4) integers")
        n = graph.shape[0]
        if graph.min() < -1 or graph.max() >= n:
            bad = graph[(graph < -1) | (graph >= n)][0]
            raise SceneFormatError(path, "graph", f"state ids in [-1, {n})", f"entry {int(bad)}")

        dist_ds = _require(f, path, "shortest_path_distance", f"({n}, {n}) integers")
        if dist_ds.shape != (n, n):
            raise SceneFormatError(path, "shortest_path_distance", f"shape ({n}, {n})", _shape(dist_ds))
        distance = _integer_array(path, "shortest_path_distance", dist_ds, f"({n}, {n}) integers")
        invalid = (distance < -1) | ((distance > n) & (distance != 1000))
        if invalid.any():
            bad = distance[invalid][0]
            raise SceneFormatError(
                path, "shortest_path_distance", f"steps in [0, {n}], or -1 or 1000 for unreachable", f"entry {int(bad)}"
            )
        distance = np.where(distance == 1000, -1, distance)

        loc_ds = _require(f, path, "location", f"({n}, 2) floats")
        if loc_ds.shape != (n, 2):
            raise SceneFormatError(path, "location", f"shape ({n}, 2)", _shape(loc_ds))
        location = np.asarray(loc_ds[()], dtype=np.float64)
        if not np.all(np.isfinite(location)):
            raise SceneFormatError(path, "location", "finite coordinates", "NaN or infinity")

        rot_ds = _require(f, path, "rotation", f"({n},) degrees in {set(ROTATIONS)}")
        if rot_ds.shape != (n,):
            raise SceneFormatError(path, "rotation", f"shape ({n},)", _shape(rot_ds))
        rotation = _integer_array(path, "rotation", rot_ds, f"({n},) degrees")
        odd = ~np.isin(rotation, ROTATIONS)
        if odd.any():
            raise SceneFormatError(path, "rotation", "degrees in {0, 90, 180, 270}", f"{int(rotation[odd][0])}")

        feat_ds = _require(f, path, "resnet_feature", f"({n}, K, D) or ({n}, D) floats")
        if feat_ds.ndim not in (2, 3) or feat_ds.shape[0] != n or 0 in feat_ds.shape:
            raise SceneFormatError(path, "resnet_feature", f"shape ({n}, K, D) or ({n}, D)", _shape(feat_ds))
        if not np.issubdtype(feat_ds.dtype, np.floating):
            raise SceneFormatError(path, "resnet_feature", "a float dtype", str(feat_ds.dtype))
        features = np.asarray(feat_ds[()], dtype=np.float32)
        if features.ndim == 2:
            features = features[:, None, :]
        if not np.all(np.isfinite(features)):
            raise SceneFormatError(path, "resnet_feature", "finite values", "NaN or infinity")

        if "observation" in f:
            obs = f["observation"]
            if obs.ndim != 4 or obs.shape[0] != n or obs.shape[3] != 3:
                raise SceneFormatError(path, "observation", f"shape ({n}, H, W, 3)", _shape(obs))
            if obs.dtype != np.uint8:
                raise SceneFormatError(path, "observation", "dtype uint8", str(obs.dtype))

        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()}
        if "training_goals" in f:
            goals_ds = f["training_goals"]
            goals = _integer_array(path, "training_goals", goals_ds, "(G,) state ids")
            if goals.ndim != 1 or (len(goals) and (goals.min() < 0 or goals.max() >= n)):
                raise SceneFormatError(path, "training_goals", f"(G,) state ids in [0, {n})", f"{goals.tolist()}")
            training_goals = tuple(int(g) for g in goals)
        else:
            training_goals = REFERENCE_TRAINING_GOALS.get((path.stem, n), ())

    warnings = _oddities(graph, distance, location, rotation) if check_consistency else []
    name = str(attrs.get("scene_name", path.stem))
    return Scene(
        path=path,
        name=name,
        location=location,
        rotation=rotation,
        graph=graph,
        distance=distance,
        features=features,
        training_goals=training_goals,
        attrs=attrs,
        warnings=tuple(warnings),
        content_hash=content_hash(graph, distance, features),
    )


def scene_paths(spec: str | Path) -> list[Path]:
    """A directory of ``*.h5`` files, or a single file."""
    spec = Path(spec)
    if spec.is_dir():
        paths = sorted(spec.glob("*.h5"))
        if not paths:
            raise SceneFormatError(spec, "(directory)", "at least one *.h5 scene", "none")
        return paths
    return [spec]
