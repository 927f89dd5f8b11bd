"""`usfnav scenes build`: generate furnished rooms, render every state, write dumps in the public layout."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import multiprocessing
import os
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from common.run_folder import atomic_write
from common.scenes.features import FeatureExtractor, make_extractor
from common.scenes.format import SceneFormatError, load_scene
from common.scenes.layout import GRID, Layout, StateGraph, generate_layout, state_graph

JITTER_SIGMA = 0.05  # metres: Zhu et al. sampled "a small Gaussian offset" for each extra feature
CHUNK = 16  # states rendered per worker task


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    name: str
    room_type: str
    locations: int  # free grid cells; the scene has 4x as many states
    goals: int = 5
    tolerance: float = 0.03  # allowed relative error of the free area


# The thesis's scenes: bathroom_02 180, bedroom_04 408, kitchen_02 676, living_room_08 468 states.
PRESETS = {
    "tiny": (SceneSpec("tiny_living_room", "living_room", 13, tolerance=0.15),),  # at most 64 states),
    "thesis": (
        SceneSpec("bathroom", "bathroom", 45),
        SceneSpec("bedroom", "bedroom", 102),
        SceneSpec("kitchen", "kitchen", 169),
        SceneSpec("living_room", "living_room", 117),
    ),
}


def spread_goals(graph: StateGraph, count: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest-point sampling over locations, so that training goals cover the room."""
    cells, first = np.unique(graph.location, axis=0, return_index=True)
    chosen = [int(rng.integers(len(cells)))]
    gap = np.linalg.norm(cells - cells[chosen[0]], axis=1)
    while len(chosen) < min(count, len(cells)):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.linalg.norm(cells - cells[chosen[-1]], axis=1))
    return np.array([first[c] + int(rng.integers(4)) for c in chosen], dtype=np.int64)


# One renderer per worker process and scene: EGL contexts cannot cross a fork, and building one costs ~1 s.
_renderers: dict[str, object] = {}


def _render_chunk(args) -> tuple[np.ndarray, np.ndarray]:
    model, poses, size, samples, extractor_spec, jitter_seed = args
    from common.scenes.render import SceneRenderer

    key = f"{hash(model.xml)}{size}"
    if key not in _renderers:
        for old in _renderers.values():
            old.close()
        _renderers.clear()
        _renderers[key] = SceneRenderer(model, *size)
    renderer = _renderers[key]
    extractor = _extractor_for(extractor_spec)
    rng = np.random.default_rng(jitter_seed)
    frames = np.stack([renderer.render(x, z, r) for x, z, r in poses])
    features = [extractor(frames)]
    for _ in range(samples - 1):
        offsets = rng.normal(0.0, JITTER_SIGMA, size=(len(poses), 2))
        jittered = np.stack([renderer.render(x, z, r, tuple(o)) for (x, z, r), o in zip(poses, offsets)])
        features.append(extractor(jittered))
    return frames, np.stack(features, axis=1)


_extractors: dict[tuple, FeatureExtractor] = {}


def _extractor_for(spec: tuple) -> FeatureExtractor:
    if spec not in _extractors:
        _extractors[spec] = make_extractor(*spec)
    return _extractors[spec]


def _pool(jobs: int) -> concurrent.futures.ProcessPoolExecutor:
    os.environ.setdefault("MUJOCO_GL", "egl")
    return concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


def _version() -> str:
    try:
        return metadata.version("usfnav")
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _fill(
    spec: SceneSpec,
    layout: Layout,
    graph: StateGraph,
    goals: np.ndarray,
    chunks: Iterator,
    size: tuple[int, int],
    samples: int,
    extractor_name: str,
    seed: int,
    preset: str,
    progress: tqdm,
    partial: Path,
) -> None:
    import mujoco

    n = len(graph.rotation)
    with h5py.File(partial, "w", track_order=True) as f:
        f.create_dataset("location", data=graph.location, track_times=False)
        f.create_dataset("rotation", data=graph.rotation, track_times=False)
        f.create_dataset("graph", data=graph.graph, track_times=False)
        f.create_dataset("shortest_path_distance", data=graph.distance, track_times=False)
        f.create_dataset("training_goals", data=goals, track_times=False)
        obs = f.create_dataset(
            "observation",
            shape=(n, *size, 3),
            dtype=np.uint8,
            chunks=(1, *size, 3),
            compression="gzip",
            compression_opts=1,
            fletcher32=True,  # a checksum per frame: noise in the compressed data fails the read, not silently
            track_times=False,
        )
        features = None
        start = 0
        for frames, feats in chunks:
            if features is None:
                features = f.create_dataset(
                    "resnet_feature", shape=(n, samples, feats.shape[-1]), dtype=np.float32, track_times=False
                )
            obs[start : start + len(frames)] = frames
            features[start : start + len(frames)] = feats
            start += len(frames)
            progress.update(len(frames))
        f.attrs.update(
            {
                "scene_name": spec.name,
                "room_type": spec.room_type,
                "generator": f"usfnav {_version()} scenes build (MuJoCo {mujoco.__version__})",
                "preset": preset,
                "seed": seed,
                "feature_extractor": extractor_name,
                "feature_samples": samples,
                "grid_size": GRID,
                "cells": np.array([layout.cells_x, layout.cells_z], dtype=np.int64),
                "bounds": np.array(layout.bounds, dtype=np.float64),
            }
        )


def build_preset(
    preset: str,
    out: str | Path,
    seed: int = 0,
    *,
    size: tuple[int, int] = (300, 400),
    samples: int = 1,
    extractor: str = "tinyimage",
    weights: str | None = None,
    jobs: int | None = None,
    quiet: bool = False,
) -> list[Path]:
    """Generate, render and write every scene of a preset; returns the file paths."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    if samples < 1:
        raise ValueError("--feature-samples must be at least 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specs = PRESETS[preset]
    extractor_spec = (extractor, weights)
    extractor_name = _extractor_for(extractor_spec).name  # fail here, before any rendering
    streams = np.random.SeedSequence(seed).spawn(len(specs))
    plans = []
    for spec, stream in zip(specs, streams):
        layout_seed, goal_seed, jitter_seed = stream.generate_state(3)
        layout = generate_layout(
            spec.room_type, spec.locations, np.random.default_rng(layout_seed), tolerance=spec.tolerance
        )
        graph = state_graph(layout)
        goals = spread_goals(graph, spec.goals, np.random.default_rng(goal_seed))
        plans.append((spec, layout, graph, goals, int(jitter_seed)))
    from common.scenes.render import scene_model

    total = sum(len(p[2].rotation) for p in plans)
    jobs = jobs or min(os.cpu_count() or 1, 4)
    paths = []
    with _pool(jobs) as pool, tqdm(total=total, unit="state", desc=f"rendering {preset}", disable=quiet) as progress:
        for spec, layout, graph, goals, jitter_seed in plans:
            model = scene_model(layout)
            poses = [(float(x), float(z), int(r)) for (x, z), r in zip(graph.location, graph.rotation)]
            tasks = [
                (model, poses[i : i + CHUNK], size, samples, extractor_spec, jitter_seed + i)
                for i in range(0, len(poses), CHUNK)
            ]
            path = out / f"{spec.name}.h5"
            progress.set_postfix_str(spec.name)
            chunks = pool.map(_render_chunk, tasks)
            scene = (spec, layout, graph, goals, chunks, size, samples, extractor_name, seed, preset, progress)
            atomic_write(path, functools.partial(_fill, *scene))  # a crash never leaves half a scene under its name
            load_scene(path)  # every written file must pass the same validation as a user's dump
            paths.append(path)
    return paths


def rewrite_features(
    path: str | Path, extractor: str, weights: str | None = None, batch: int = 32, quiet: bool = False
) -> str:
    """Recompute `resnet_feature` from a file's observations with another extractor (one sample)."""
    path = Path(path)
    scene = load_scene(path, check_consistency=False)
    fx = make_extractor(extractor, weights)
    n = scene.num_states
    out = None
    with h5py.File(path, "r") as f:
        obs = f["observation"] if "observation" in f else None
        if obs is None:
            raise SceneFormatError(
                path, "observation", "(N, H, W, 3) uint8 frames to extract features from", "no such key"
            )
        for i in tqdm(range(0, n, batch), desc=f"features {path.name}", unit="batch", disable=quiet):
            feats = fx(obs[i : i + batch])
            out = np.empty((n, 1, feats.shape[-1]), np.float32) if out is None else out
            out[i : i + len(feats), 0] = feats
    with h5py.File(path, "r+") as f:
        del f["resnet_feature"]
        f.create_dataset("resnet_feature", data=out, track_times=False)
        f.attrs["feature_extractor"] = fx.name
        f.attrs["feature_samples"] = 1
    return fx.name
