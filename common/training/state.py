"""What every trainer holds: the shared parameters, optimiser, beta and counters; checkpoints; episode
statistics; the status line, the stopping rules and summary.json.

The in-process Hogwild trainer and the distributed learner both build on `TrainingState`, so a run's
checkpoint, config.toml and summary.json look the same whichever of them produced it.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from common.agents.losses import LossWeights, dual_ascent_beta
from common.agents.networks import PRETRAINED_AGENTS, build_network, input_tables
from common.agents.optim import SharedRMSProp, annealed_lr
from common.dashboard.telemetry import RunTelemetry
from common.scenes.format import Scene
from common.training.checkpoint import load_checkpoint, save_checkpoint
from common.training.config import TrainConfig

EPISODE_WINDOW = 100


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def build_agent(
    config: TrainConfig, scenes: Sequence[Scene], device: torch.device | str = "cpu"
) -> tuple[torch.nn.Module, list | None]:
    """The configured agent for these scenes, and the per-scene input tables it reads (None: features)."""
    tables = input_tables(config.agent, scenes)
    feature_dim = tables[0].shape[1] if tables else scenes[0].feature_dim
    pretrained = load_checkpoint(config.pretrained) if config.agent in PRETRAINED_AGENTS and config.pretrained else None
    return build_network(config.agent, feature_dim, config.history, len(scenes), pretrained).to(device), tables


class EpisodeLog:
    """Finished episodes per (scene, goal): what the status line and summary.json report."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_task: dict[tuple[str, int], collections.deque] = collections.defaultdict(
            lambda: collections.deque(maxlen=EPISODE_WINDOW)
        )
        self.count = 0
        self.frozen = False

    def freeze(self) -> None:
        """Keep the statistics as they were when the run ended: episodes that workers or actors finish
        after the stopping decision would otherwise change a target that was already met."""
        with self.lock:
            self.frozen = True

    def add(self, scene: str, goal: int, length: int, shortest: int, reward: float, max_value: float) -> None:
        with self.lock:
            if self.frozen:
                return
            self.by_task[(scene, goal)].append((length, shortest, reward, max_value))
            self.count += 1

    def per_task(self) -> dict[tuple[str, int], tuple[int, float, float, float, float]]:
        """(scene, goal) -> (episodes in window, mean length, mean shortest path from the same starts,
        mean episode reward, mean of each episode's max value)."""
        with self.lock:
            return self._per_task()

    def _per_task(self) -> dict[tuple[str, int], tuple[int, float, float, float, float]]:
        return {
            k: (len(v), *(float(np.mean([e[i] for e in v])) for i in range(4))) for k, v in self.by_task.items() if v
        }

    def freeze_if(self, test: Callable[[dict], bool]) -> bool:
        """Freeze when `test` holds for the current per-task statistics, atomically: no episode can
        slip in between the check and the freeze."""
        with self.lock:
            if not self.frozen and test(self._per_task()):
                self.frozen = True
            return self.frozen

    def per_scene(self) -> dict[str, tuple[float, float]]:
        with self.lock:
            grouped = collections.defaultdict(list)
            for (scene, _), episodes in self.by_task.items():
                grouped[scene].extend(episodes)
            return {
                s: (float(np.mean([e[0] for e in v])), float(np.mean([e[1] for e in v]))) for s, v in grouped.items()
            }


class TrainingState:
    """Shared parameters and everything a checkpoint restores. `updates` doubles as the policy version:
    it counts applied updates, is saved, and so keeps increasing across `--resume`."""

    def __init__(
        self,
        config: TrainConfig,
        scenes: Sequence[Scene],
        tasks: Sequence[tuple[int, int]],
        out: str | Path,
        resume: bool = False,
    ):
        self.config = config
        self.scenes = list(scenes)
        self.tasks = list(tasks)
        self.out = Path(out)
        self.device = pick_device(config.device)
        self.net, self.input_tables = build_agent(config, self.scenes, self.device)
        self.optimizer = SharedRMSProp(self.net.parameters(), config.rmsprop_alpha, config.rmsprop_eps)
        self.beta = 0.0  # the bottleneck's Lagrange multiplier: shared and saved, but never differentiated
        self.frames = 0
        self.updates = 0
        self.episodes = EpisodeLog()
        self.counter_lock = threading.Lock()
        self.stop = threading.Event()
        self.latest_losses: dict[str, float] = {}
        self.curve: list[tuple[int, int, int]] | None = (
            None  # set to a list to keep (frames, length, shortest) per episode
        )
        self.telemetry: RunTelemetry | None = None
        self.weights = LossWeights(config.entropy, config.value_weight, config.successor_coef, config.info_budget)
        if resume:
            self.restore(self.out / "checkpoint.pt")

    def record_episode(
        self, scene: int, goal: int, length: int, shortest: int, reward: float, max_value: float
    ) -> None:
        self.episodes.add(self.scenes[scene].name, goal, length, shortest, reward, max_value)
        telemetry = self.telemetry
        if telemetry is not None:
            telemetry.episode(self.scenes[scene].name, goal, length, shortest, reward, max_value, self.times())
        if self.curve is not None:
            self.curve.append((self.frames, length, shortest))

    def apply_update(self, grads: Sequence[torch.Tensor | None], frames: int, kl: float | None = None) -> int:
        """One shared-RMSProp step at the annealed rate, the dual-ascent beta, the counters; no lock, so
        concurrent callers race on the parameters exactly as Hogwild allows. Returns the new version."""
        cfg = self.config
        self.optimizer.step(grads, annealed_lr(cfg.lr, self.frames, cfg.lr_anneal_frames))
        if kl is not None:
            self.beta = dual_ascent_beta(self.beta, kl, cfg.info_budget, cfg.beta_step)
        with self.counter_lock:
            self.frames += frames
            self.updates += 1
            return self.updates

    # --- telemetry: the dashboard's recording and metrics.jsonl ----------------------------------
    def open_telemetry(
        self, run: str, serve_on: str | None, save_remote: bool = False, log: Callable[[str], None] = print
    ) -> RunTelemetry:
        self.telemetry = RunTelemetry(self.config, self.scenes, self.tasks, self.out, run, serve_on, save_remote, log)
        return self.telemetry

    def times(self) -> dict:
        return {"frames": self.frames, "version": self.updates, "wall": time.time()}

    def metrics(self, fps: float, ups: float, seconds: float) -> dict[str, float | None]:
        """The learner curves' latest values (`seconds` since the last call), by their path under /learner."""
        losses = self.latest_losses
        values = {
            "throughput/frames_per_second": fps,
            "throughput/updates_per_second": ups,
            "loss/total": losses.get("loss"),
            "loss/policy": losses.get("policy_loss"),
            "loss/value": losses.get("value_loss"),
            "loss/successor_features": losses.get("sf_loss"),
            "entropy": losses.get("entropy"),
        }
        if self.config.agent == "vusfa":
            values.update({"vusfa/beta": float(self.beta), "vusfa/kl": losses.get("kl")})
        return values

    def log_metrics(self, fps: float, ups: float, seconds: float) -> None:
        self.telemetry.flush()
        self.telemetry.scalars(self.metrics(fps, ups, seconds), self.times())

    # --- checkpoints ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "agent": self.config.agent,
            "model": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "beta": float(self.beta),
            "frames": int(self.frames),
            "updates": int(self.updates),
            "episodes": int(self.episodes.count),
            "config": self.config.to_dict(),
            "scenes": [{"name": s.name, "content_hash": s.content_hash, "states": s.num_states} for s in self.scenes],
            "tasks": [list(t) for t in self.tasks],
        }

    def restore(self, path: Path) -> None:
        state = load_checkpoint(path)
        if state["agent"] != self.config.agent:
            raise ValueError(f"{path} holds a {state['agent']} agent, not {self.config.agent}")
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.beta, self.frames, self.updates = state["beta"], state["frames"], state["updates"]

    def checkpoint(self) -> Path:
        return save_checkpoint(self.out / "checkpoint.pt", self.state())

    # --- progress, stopping rules and the summary ----------------------------------------------
    def reached_target(self, per_task: dict | None = None) -> bool:
        """Every task's mean episode length over its last episodes is within target_ratio of optimal."""
        ratio, needed = self.config.target_ratio, self.config.target_min_episodes
        if ratio <= 0:
            return False
        per_task = self.episodes.per_task() if per_task is None else per_task
        keys = {(self.scenes[s].name, g) for s, g in self.tasks}
        return all(
            k in per_task and per_task[k][0] >= min(needed, EPISODE_WINDOW) and per_task[k][1] <= ratio * per_task[k][2]
            for k in keys
        )

    def status_parts(self) -> list[str]:
        """Extra status fields a subclass reports (the learner: actors, lag, drops)."""
        return []

    def status_line(self, fps: float) -> str:
        parts = [f"frames {self.frames:,}", f"{fps:,.0f} frames/s", f"updates {self.updates:,}", *self.status_parts()]
        for scene, (length, shortest) in sorted(self.episodes.per_scene().items()):
            parts.append(f"{scene} len {length:.1f} (shortest {shortest:.1f})")
        losses = self.latest_losses
        if losses:
            parts.append(
                f"entropy {losses['entropy']:.3f} loss pi {losses['policy_loss']:.3f} v {losses['value_loss']:.3f}"
                + (f" sf {losses['sf_loss']:.4f}" if losses["sf_loss"] else "")
            )
        if self.config.agent == "vusfa":
            parts.append(f"beta {self.beta:.2e} kl {losses.get('kl', float('nan')):.3f}")
        return " | ".join(parts)

    def monitor(self, log: Callable[[str], None], start: float) -> None:
        """Status lines, periodic checkpoints and the stopping rules, until `stop` is set."""
        cfg = self.config
        deadline = start + cfg.minutes * 60 if cfg.minutes else math.inf
        last_status, last_frames, last_checkpoint = start, self.frames, start
        last_metrics, metrics_frames, metrics_updates = start, self.frames, self.updates
        while not self.stop.wait(0.2):
            now = time.perf_counter()
            if now >= deadline or self.frames >= cfg.frames or self.episodes.freeze_if(self.reached_target):
                self.stop.set()
            if self.telemetry is not None and now - last_metrics >= cfg.metrics_seconds:
                seconds = now - last_metrics
                self.log_metrics(
                    (self.frames - metrics_frames) / seconds, (self.updates - metrics_updates) / seconds, seconds
                )
                last_metrics, metrics_frames, metrics_updates = now, self.frames, self.updates
            if now - last_status >= cfg.status_seconds:
                log(self.status_line((self.frames - last_frames) / (now - last_status)))
                last_status, last_frames = now, self.frames
            if now - last_checkpoint >= cfg.checkpoint_seconds:
                self.checkpoint()
                last_checkpoint = now
        self.episodes.freeze()

    def finish(self, start_frames: int, start: float, log: Callable[[str], None]) -> dict:
        """The final checkpoint and summary.json."""
        wall = time.perf_counter() - start
        path = self.checkpoint()
        summary = self.summary(wall, (self.frames - start_frames) / wall, path)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        log(self.status_line(summary["frames_per_second"]))
        if self.telemetry is not None:
            self.telemetry.event(f"run finished: {self.frames:,} frames, {self.updates:,} updates", self.times())
            problems = self.telemetry.close()
            if problems:
                log(problems)
        return summary

    def summary(self, wall: float, fps: float, checkpoint: Path) -> dict:
        per_task = self.episodes.per_task()
        return {
            "agent": self.config.agent,
            "frames": int(self.frames),
            "frames_per_second": fps,
            "updates": int(self.updates),
            "wall_seconds": wall,
            "reached_target": self.reached_target() if self.config.target_ratio > 0 else None,
            "checkpoint": str(checkpoint),
            "tasks": [self._task_summary(self.scenes[s].name, g, per_task) for s, g in dict.fromkeys(self.tasks)],
        }

    @staticmethod
    def _task_summary(scene: str, goal: int, per_task: dict) -> dict:
        episodes, length, shortest, reward, max_value = per_task.get((scene, goal), (0, None, None, None, None))
        return {
            "scene": scene,
            "goal": goal,
            "episodes": episodes,
            "mean_length_last_100": length,
            "mean_shortest_last_100": shortest,
            "mean_reward_last_100": reward,
            "mean_max_value_last_100": max_value,
        }
