"""Traced environments: where an agent walks, drawn on its scene's map, and what it sees.

A few environments of a vector env are traced (config `trace_envs`). After every step the collector
hands over the actions and the env's info; the tracer keeps each traced env's current episode as global
state ids and logs, under `/map/<scene>/agents/<who>/env<i>/`:
- `current` and `heading`: the last `TAIL_POINTS` positions of the running episode and an arrow for
  the heading, redrawn at most every `LIVE_SECONDS`;
- `start`: where the running episode started;
- `episode/<k mod 8>`: each finished episode's whole path, in a new colour per episode, with the
  scene-local state ids and actions it took (so the path can be checked against the scene's graph).
Every `image_every` steps the first-person frame goes to `/view/<who>/env<i>/observation`, and the goal
frame to `/view/<who>/env<i>/goal` once. Frames are read from the scene file in the logging thread.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import h5py
import numpy as np
import rerun as rr

from common.dashboard.recorder import Recorder
from common.dashboard.scene_map import ARROW_LENGTH, EPISODE_COLOURS, SceneMap, episode_colour, heading
from common.env.vector import VectorNavigationEnv
from common.scenes.format import Scene

TAIL_POINTS = 64
LIVE_SECONDS = 0.1  # the running episode's tail and heading are redrawn at most this often (10 Hz)
JPEG_QUALITY = 80


def map_entity(scene: Scene) -> str:
    return f"/map/{scene.name}"


def view_entity(who: str, env: int) -> str:
    return f"/view/{who}/env{env}"


def has_observations(scene: Scene) -> bool:
    with h5py.File(scene.path, "r") as f:
        return "observation" in f


class EnvTracer:
    def __init__(
        self,
        recorder: Recorder,
        env: VectorNavigationEnv,
        scenes: Sequence[Scene],
        who: str,
        envs: int,
        image_every: int,
    ):
        self.recorder, self.env, self.scenes, self.who, self.image_every = recorder, env, list(scenes), who, image_every
        self.traced = list(range(min(envs, env.num_envs)))
        self.maps = {int(s): SceneMap(self.scenes[s]) for s in {int(env.scene_index[i]) for i in self.traced}}
        self.images = {s: has_observations(self.scenes[s]) for s in self.maps}
        self.paths = {i: [int(env.state[i])] for i in self.traced}
        self.actions: dict[int, list[int]] = {i: [] for i in self.traced}
        self.episodes = {i: 0 for i in self.traced}
        self.steps = 0
        self.next_live = 0.0
        for i in self.traced:
            self._log_start(i, {"wall": time.time()})
            scene = int(env.scene_index[i])
            if self.images[scene]:
                goal = int(env.local_state(env.goal[i : i + 1])[0])
                self.recorder.log(f"{view_entity(who, i)}/goal", self._frame(scene, goal), static=True)

    @property
    def views(self) -> list[str]:
        return [view_entity(self.who, i) for i in self.traced if self.images[int(self.env.scene_index[i])]]

    def _entity(self, i: int) -> str:
        return f"{map_entity(self.scenes[int(self.env.scene_index[i])])}/agents/{self.who}/env{i}"

    def _frame(self, scene: int, state: int):
        return lambda: rr.Image(self.scenes[scene].observations([state])[0]).compress(jpeg_quality=JPEG_QUALITY)

    def _log_start(self, i: int, times: dict) -> None:
        start, colour = self.paths[i][0], episode_colour(self.episodes[i])
        scene_map, location = self.maps[int(self.env.scene_index[i])], self.env.location
        self.recorder.log(
            f"{self._entity(i)}/start",
            lambda: rr.Points2D(scene_map.to_map(location[[start]]), radii=0.2, colors=[colour], draw_order=4.0),
            times,
        )

    def step(self, actions: np.ndarray, info: dict, done: np.ndarray, version: int) -> None:
        """Called by the collector after each env step. Only bookkeeping happens here; archetypes are
        built in the logging thread, and the running episode is redrawn at most every LIVE_SECONDS."""
        self.steps += 1
        times = {"version": version, "wall": time.time()}
        now = time.monotonic()
        live = now >= self.next_live
        if live:
            self.next_live = now + LIVE_SECONDS
        image = self.steps % self.image_every == 0
        for i in self.traced:
            self.actions[i].append(int(actions[i]))
            state = int(info["final_state"][i]) if done[i] else int(info["state"][i])
            self.paths[i].append(state)
            if live or done[i]:
                self._log_current(i, state, times)
            if done[i]:
                self._log_episode(i, times)
                self.episodes[i] += 1
                self.paths[i], self.actions[i] = [int(info["state"][i])], []
                self._log_start(i, times)
            scene = int(self.env.scene_index[i])
            if image and self.images[scene]:
                self.recorder.log(
                    f"{view_entity(self.who, i)}/observation",
                    self._frame(scene, int(self.env.local_state(np.array([state]))[0])),
                    times,
                )

    def _log_current(self, i: int, state: int, times: dict) -> None:
        env, scene_map = self.env, self.maps[int(self.env.scene_index[i])]
        tail, colour, entity = self.paths[i][-TAIL_POINTS:], episode_colour(self.episodes[i]), self._entity(i)

        def build():
            points = scene_map.to_map(env.location[tail])
            return [
                (f"{entity}/current", rr.LineStrips2D([points], colors=[colour], radii=0.05, draw_order=5.0)),
                (
                    f"{entity}/heading",
                    rr.Arrows2D(
                        origins=points[-1:],
                        vectors=(heading(env.rotation[state]) * ARROW_LENGTH)[None],
                        colors=[colour],
                        radii=0.07,
                        draw_order=6.0,
                    ),
                ),
            ]

        self.recorder.log(entity, build, times)

    def _log_episode(self, i: int, times: dict) -> None:
        env, scene_map, k = self.env, self.maps[int(self.env.scene_index[i])], self.episodes[i]
        path, actions = self.paths[i], self.actions[i]

        def build():
            strip = rr.LineStrips2D(
                [scene_map.to_map(env.location[path])], colors=[episode_colour(k)], radii=0.04, draw_order=4.0
            )
            return [
                strip,
                rr.AnyValues(
                    states=env.local_state(np.array(path, dtype=np.int64)).tolist(),
                    actions=actions,
                    episode=[k],
                    goal=env.local_state(env.goal[i : i + 1]).tolist(),
                ),
            ]

        self.recorder.log(f"{self._entity(i)}/episode/{k % len(EPISODE_COLOURS)}", build, times)
