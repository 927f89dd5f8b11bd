"""What every trainer holds: the shared parameters, optimiser, beta and counters; checkpoints; episode
statistics; the status line, the stopping rules and summary.json.

The in-process Hogwild trainer and the distributed learner both build on `TrainingState`, so a run's
checkpoint, config.toml and summary.json look the same whichever of them produced it.
"""

from __future__ import annotations

import logging
import math
import shutil
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from common.agents.losses import dual_ascent_beta
from common.agents.optim import SharedRMSProp, annealed_lr
from common.dashboard.telemetry import RunTelemetry
from common.env.episodes import Episode
from common.env.goal_split import HELDOUT, refuse_heldout_tasks
from common.logs import reason
from common.run_folder import RunFolder, atomic_write, utc_now, write_json_atomically, write_text_atomically
from common.scenes.format import Scene
from common.training.checkpoint import load_checkpoint, load_training_checkpoint, save_checkpoint
from common.training.config import NETWORK_SHAPE_KEYS, TrainConfig
from common.training.episode_log import EPISODE_WINDOW, EpisodeLog
from common.training.hindsight import hindsight_goals
from common.training.provenance import provenance
from common.training.rollout import Rollout, Update, compute_update


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def standardized(table: np.ndarray) -> np.ndarray:
    """A scene's (N, D) input table with each dimension shifted to mean 0 and scaled to sd 1 over the scene's
    states. The tiny-image features of generated scenes share most of their length (cosine 0.92 between any
    two states of the thesis preset's bathroom): raw, the first layer must learn from the small part that
    differs; centred and scaled, that part is all it sees. docs/agents.md has the measured effect."""
    table = np.asarray(table, dtype=np.float32)
    spread = np.maximum(table.std(axis=0), 1e-3)  # a constant dimension stays at 0 instead of dividing by 0
    return (table - table.mean(axis=0)) / spread


def build_agent(
    config: TrainConfig, scenes: Sequence[Scene], device: torch.device | str = "cpu"
) -> tuple[torch.nn.Module, list | None]:
    """The configured agent for these scenes, and the per-scene input tables it reads (None: features)."""
    agent = config.agent_spec
    tables = agent.input_tables(scenes)
    if config.standardize_inputs:
        tables = [standardized(t) for t in (tables or [s.features[:, 0, :] for s in scenes])]
    feature_dim = tables[0].shape[1] if tables else scenes[0].feature_dim
    pretrained = load_checkpoint(config.pretrained) if agent.pretrained and config.pretrained else None
    if pretrained is not None and config.goal_split == HELDOUT:
        index = {scene.name: i for i, scene in enumerate(scenes)}
        goals = [(index[name], goal) for name, goal in pretrained.get("goals", []) if name in index]
        refuse_heldout_tasks(scenes, goals, f"pretrained = {config.pretrained} (its usfnav pretrain goals)")
    return agent.build(feature_dim, config.history, len(scenes), pretrained).to(device), tables


class TrainingState:
    """Shared parameters and everything a checkpoint restores. `updates` counts applied updates; the policy
    `version` is `updates` plus `version_base`, saved with the checkpoint, so it keeps increasing across
    `--resume` (a distributed learner also raises the base past the versions a killed learner may have
    published after its last checkpoint)."""

    log = logging.getLogger("usfnav.train")  # status lines and the end of the run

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
        self.folder = RunFolder(out)
        self.device = pick_device(config.device)
        # the run's seed decides the initial weights too, so that a one-worker run repeats update for update
        torch.manual_seed(config.seed)
        self.net, self.input_tables = build_agent(config, self.scenes, self.device)
        self.hindsight = hindsight_goals(self.scenes, config)
        self.optimizer = SharedRMSProp(self.net.parameters(), config.rmsprop_alpha, config.rmsprop_eps)
        self.beta = 0.0  # the bottleneck's Lagrange multiplier: shared and saved, but never differentiated
        self.frames = 0
        self.updates = 0
        self.version_base = 0
        self.write_failures: dict[str, float] = {}  # what could not be written, and when that was last said
        self.episodes = EpisodeLog()
        self.counter_lock = threading.Lock()
        self.stop = threading.Event()
        self.latest_losses: dict[str, float] = {}
        # set to a list to keep (frames, length, shortest) per episode
        self.curve: list[tuple[int, int, int]] | None = None
        self.telemetry: RunTelemetry | None = None
        # each task's start-curriculum radius from the checkpoint resumed (start_curriculum only)
        self.resumed_radii: dict[tuple[int, int], int] = {}
        self.stopped: str | None = None  # why the run ends: frames, minutes, target, a signal's name, error
        self.best_ratio: float | None = None  # the best checkpoint's worst-goal length ratio (lower is better)
        self.checkpoints_saved = 0
        # the wall time of the run's segments before --resume, to the checkpoint resumed (None: a checkpoint
        # saved before checkpoints kept it), and when this process's segment began (start_clock)
        self.earlier_wall_seconds: float | None = 0.0
        self.clock_started: float | None = None
        self.provenance = provenance(config.seed, config.precision, self.device, self.scenes)
        if resume:
            self.restore(self.folder.checkpoint)

    def record_episode(self, episode: Episode) -> None:
        scene = self.scenes[episode.scene].name
        self.episodes.add(scene, episode)
        telemetry = self.telemetry
        if telemetry is not None:
            telemetry.episode(scene, episode, self.times())
        if self.curve is not None:
            self.curve.append((self.frames, episode.length, episode.shortest))

    def apply_update(self, update: Update) -> int:
        """One shared-RMSProp step at the annealed rate, the dual-ascent beta, the counters; no lock, so
        concurrent callers race on the parameters exactly as Hogwild allows. Returns the new version.

        The frame budget and the target are checked here, right after the update that counts the frames, not by
        the monitor's clock: a run then ends on the same update on a fast machine and a slow one, and a
        one-worker run with a fixed seed is deterministic."""
        cfg = self.config
        self.optimizer.step(update.grads, annealed_lr(cfg.lr, self.frames, cfg.lr_anneal_frames))
        if update.kl is not None:
            self.beta = dual_ascent_beta(self.beta, update.kl, cfg.info_budget, cfg.beta_step)
        self.latest_losses = update.losses or self.latest_losses
        with self.counter_lock:
            self.frames += update.frames
            self.updates += 1
            version = self.version
        if self.frames >= cfg.frames:
            self.end("frames")
        elif cfg.target_ratio > 0 and self.episodes.freeze_if(self.reached_target):
            self.end("target")
        return version

    def end(self, why: str) -> None:
        """Stop the run, for the first reason given (frames, minutes, target, a signal's name, error: ...)."""
        with self.counter_lock:
            self.stopped = self.stopped or why
        self.stop.set()

    @property
    def version(self) -> int:
        return self.updates + self.version_base

    def sync(self, local: torch.nn.Module) -> None:
        """A worker's copy of the network takes the shared parameters."""
        if local is self.net:
            return
        with torch.no_grad():
            for mine, shared in zip(local.parameters(), self.net.parameters()):
                mine.copy_(shared)

    def learn(self, local: torch.nn.Module, rollout: Rollout, table: torch.Tensor | None, vtrace: bool = False) -> int:
        """One learning step from one rollout, as the trainer's workers and the learner's appliers take it:
        the gradients of `local` (synced before) on the rollout, applied to the shared parameters."""
        update = compute_update(local, rollout, table, self.config, self.beta, vtrace, self.hindsight)
        return self.apply_update(update)

    # --- telemetry: the dashboard's recording and metrics.jsonl ----------------------------------
    def begin(self, run: str, serve_on: str | None, save_remote: bool = False) -> RunTelemetry:
        """The run folder with the run's config.toml, and its telemetry (the dashboard's server on the
        interface `serve_on`; `save_remote`: other processes log into the recording too)."""
        cfg = self.config
        self.folder.path.mkdir(parents=True, exist_ok=True)
        write_text_atomically(self.folder.config, cfg.to_toml())
        self.telemetry = RunTelemetry(
            self.scenes,
            self.tasks,
            self.folder.path,
            run,
            enabled=cfg.dashboard,
            port=cfg.dashboard_port,
            memory_limit=cfg.dashboard_memory,
            bottleneck=cfg.agent_spec.bottleneck,
            serve_on=serve_on,
            save_remote=save_remote,
        )
        return self.telemetry

    def times(self) -> dict:
        return {"frames": self.frames, "version": self.version, "wall": time.time()}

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
        if self.config.agent_spec.bottleneck:
            values.update({"vusfa/beta": float(self.beta), "vusfa/kl": losses.get("kl")})
        return values

    def log_metrics(self, fps: float, ups: float, seconds: float) -> None:
        self.telemetry.flush()
        self.telemetry.scalars(self.metrics(fps, ups, seconds), self.times())

    # --- checkpoints ---------------------------------------------------------------------------
    def curriculum_radii(self) -> dict[tuple[int, int], int]:
        """Each task's start radius, where this trainer's own environments keep a curriculum."""
        return {}

    def state(self) -> dict:
        return {
            "agent": self.config.agent,
            "model": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "beta": float(self.beta),
            "frames": int(self.frames),
            "updates": int(self.updates),
            "version": int(self.version),
            "episodes": int(self.episodes.count),
            "config": self.config.to_dict(),
            "scenes": [{"name": s.name, "content_hash": s.content_hash, "states": s.num_states} for s in self.scenes],
            "tasks": [list(t) for t in self.tasks],
            "curriculum": [[scene, goal, radius] for (scene, goal), radius in self.curriculum_radii().items()],
            "best_ratio": self.best_ratio,
            "wall_seconds": self.run_wall_seconds(),
            "provenance": {**self.provenance, "saved": utc_now()},
        }

    def restore(self, path: Path) -> None:
        """Parameters, optimiser statistics, beta and counters from a checkpoint that checks out
        (`load_training_checkpoint`) and fits this run: the same scenes, agent and network shape."""
        saved = load_training_checkpoint(path, self.scenes)
        state = saved.state
        reshaped = [
            f"{key} {getattr(saved.config, key)} -> {getattr(self.config, key)}"
            for key in NETWORK_SHAPE_KEYS
            if getattr(saved.config, key) != getattr(self.config, key)
        ]
        if reshaped:
            raise ValueError(
                f"--resume: the config changes the network's shape ({', '.join(reshaped)}); resume with the "
                f"checkpoint's values or train a new run in another folder"
            )
        if self.config.goal_split == HELDOUT and saved.config.goal_split != HELDOUT:
            raise ValueError(
                f"--resume: {path} trained without the held-out goal split, perhaps on held-out goals; a run "
                "with goal_split = heldout starts in another folder"
            )
        try:
            self.net.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
            raise ValueError(f"{path} does not fit this {self.config.agent} network ({reason(exc)})") from None
        self.beta, self.frames, self.updates = state["beta"], state["frames"], state["updates"]
        self.version_base = state.get("version", self.updates) - self.updates
        self.resumed_radii = {(scene, goal): radius for scene, goal, radius in state.get("curriculum", [])}
        self.best_ratio = state.get("best_ratio")
        self.earlier_wall_seconds = state.get("wall_seconds")
        self.log.info(f"resumed from {saved.describe()}")
        dropped = self.folder.drop_metrics_after(self.frames)
        if dropped:
            self.log.info(
                f"{self.folder.metrics}: dropped the {dropped:,} rows logged after this checkpoint, whose training "
                "is done again now"
            )

    def start_clock(self) -> tuple[int, float]:
        """The frames and the time.perf_counter() this process's training begins at."""
        self.clock_started = time.perf_counter()
        return self.frames, self.clock_started

    def run_wall_seconds(self, segment: float | None = None) -> float | None:
        """The run's wall time, every segment: those before --resume, to the checkpoint resumed, and this
        process's `segment` seconds (by default, so far); None when a checkpoint resumed did not keep its own."""
        if self.earlier_wall_seconds is None:
            return None
        if segment is None:
            segment = 0.0 if self.clock_started is None else time.perf_counter() - self.clock_started
        return self.earlier_wall_seconds + segment

    def worst_ratio(self) -> float | None:
        """The worst task's mean episode length over its shortest path, once every task has as many episodes as
        the target needs: what the best checkpoint is chosen by."""
        per_task = self.episodes.per_task()
        needed = min(self.config.target_min_episodes, EPISODE_WINDOW)
        keys = {(self.scenes[s].name, g) for s, g in self.tasks}
        if not all(k in per_task and per_task[k][0] >= needed for k in keys):
            return None
        return max(per_task[k][1] / max(per_task[k][2], 1e-9) for k in keys)

    def checkpoint(self) -> Path:
        """checkpoint.pt, the latest; checkpoint-best.pt when this one's worst goal is the best yet; and
        checkpoint-<frames>.pt every keep_checkpoints_every-th time. A copy of the file just written is
        taken for the others, each atomically."""
        ratio = self.worst_ratio()
        better = ratio is not None and (self.best_ratio is None or ratio < self.best_ratio)
        if better:
            self.best_ratio = ratio
        path = save_checkpoint(self.folder.checkpoint, self.state())
        self.checkpoints_saved += 1
        every = self.config.keep_checkpoints_every
        copies = [self.folder.best_checkpoint] if better else []
        if every and self.checkpoints_saved % every == 0:
            copies.append(self.folder.numbered_checkpoint(self.frames))
        for copy in copies:
            atomic_write(copy, lambda partial: shutil.copyfile(path, partial))
        return path

    def report_write_failure(self, what: str, error: OSError, attempted_at: float) -> None:
        """Once per checkpoint interval, whatever keeps failing (a full disk): training goes on. The interval
        is counted between attempts (time.perf_counter() when each began), not failures: checkpoints are
        attempted once per interval, and a write that fails sooner than the one before must still be said."""
        if attempted_at - self.write_failures.get(what, -math.inf) >= self.config.checkpoint_seconds:
            self.write_failures[what] = attempted_at
            self.log.error(f"{what} not written: {reason(error)}; training goes on, the previous one stays valid")

    def tick(self) -> None:
        """Periodic work a subclass adds to the monitor's loop (the learner reserves versions)."""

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

    def status_line(self, fps: float, elapsed: float, recent_fps: float | None = None) -> str:
        """`fps` over the last interval; `elapsed` seconds since this process started training (the time limit
        counts from there); `recent_fps`, the rate over about the last minute, gives the ETA (None: the run
        has ended, no ETA)."""
        cfg = self.config
        parts = [*budget_shares(self.frames, cfg.frames, elapsed, cfg.minutes), f"{fps:,.0f} frames/s"]
        if recent_fps is not None:
            parts.append(eta_text(self.frames, cfg.frames, elapsed, cfg.minutes, recent_fps))
        parts += [f"updates {self.updates:,}", *self.status_parts()]
        if self.config.start_curriculum:
            parts.append(f"goals past the curriculum {self.episodes.tasks_seen()}/{len(set(self.tasks))}")
        for scene, (length, shortest) in sorted(self.episodes.per_scene().items()):
            parts.append(f"{scene} len {length:.1f} (shortest {shortest:.1f})")
        losses = self.latest_losses
        if losses:  # an actor's gradient may name fewer losses than this side computes
            nan = math.nan
            parts.append(
                f"entropy {losses.get('entropy', nan):.3f} loss pi {losses.get('policy_loss', nan):.3f} "
                f"v {losses.get('value_loss', nan):.3f}"
                + (f" sf {losses['sf_loss']:.4f}" if losses.get("sf_loss") else "")
            )
        if self.config.agent_spec.bottleneck:
            parts.append(f"beta {self.beta:.2e} kl {losses.get('kl', float('nan')):.3f}")
        return " | ".join(parts)

    def monitor(self, start: float) -> None:
        """Status lines, periodic checkpoints and the time limit, until `stop` is set (the frame budget and the
        target are checked by `apply_update`)."""
        cfg = self.config
        deadline = start + cfg.minutes * 60 if cfg.minutes else math.inf
        last_status, last_frames, last_checkpoint = start, self.frames, start
        rate_samples = [(start, self.frames)]  # (time, frames) at recent status lines, for the ETA
        last_metrics, metrics_frames, metrics_updates = start, self.frames, self.updates
        while not self.stop.wait(0.2):
            now = time.perf_counter()
            if now >= deadline:
                self.end("minutes")
            if self.telemetry is not None and now - last_metrics >= cfg.metrics_seconds:
                seconds = now - last_metrics
                self.log_metrics(
                    (self.frames - metrics_frames) / seconds, (self.updates - metrics_updates) / seconds, seconds
                )
                last_metrics, metrics_frames, metrics_updates = now, self.frames, self.updates
            if now - last_status >= cfg.status_seconds:
                fps = (self.frames - last_frames) / (now - last_status)
                self.log.info(self.status_line(fps, now - start, recent_frame_rate(rate_samples, now, self.frames)))
                last_status, last_frames = now, self.frames
            if now - last_checkpoint >= cfg.checkpoint_seconds:
                try:
                    self.checkpoint()
                except OSError as exc:
                    self.report_write_failure("checkpoint", exc, now)
                last_checkpoint = now
            self.tick()
        self.episodes.freeze()

    def finish(self, start_frames: int, start: float) -> dict:
        """The final checkpoint and summary.json."""
        wall = time.perf_counter() - start
        try:
            path = self.checkpoint()
        except OSError as exc:  # a full disk: the last checkpoint that was written stays the run's
            self.log.error(f"the final checkpoint was not written ({reason(exc)}); {self.folder.checkpoint} is older")
            path = self.folder.checkpoint
        summary = self.write_summary(start_frames, wall, path)
        self.log.info(self.status_line(summary["frames_per_second"], wall))
        for line in summary_lines(summary):
            self.log.info(line)
        if self.telemetry is not None:
            self.telemetry.event(f"run finished: {self.frames:,} frames, {self.updates:,} updates", self.times())
            problems = self.telemetry.close()
            if problems:
                self.log.warning(problems)
        return summary

    def fail(self, start_frames: int, start: float) -> None:
        """After a crash: summary.json says so (the last periodic checkpoint stays the run's), and the
        recording is closed."""
        self.write_summary(start_frames, time.perf_counter() - start, self.folder.checkpoint)
        if self.telemetry is not None:
            self.telemetry.close()

    def write_summary(self, start_frames: int, wall: float, checkpoint: Path) -> dict:
        """summary.json, after `wall` seconds of this process's run, which began at `start_frames` (a failed
        write is logged: the run's end goes on). wall_seconds and frames_per_second are this process's;
        run_wall_seconds adds the segments before a --resume."""
        summary = self.summary(wall, (self.frames - start_frames) / wall, checkpoint)
        summary.update({"resumed_at_frames": start_frames or None, "run_wall_seconds": self.run_wall_seconds(wall)})
        try:
            write_json_atomically(self.folder.summary, summary)
        except OSError as exc:
            self.log.error(f"{self.folder.summary} not written: {reason(exc)}")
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
            "stopped": self.stopped,
            "checkpoint": str(checkpoint),
            "best_checkpoint": str(self.folder.best_checkpoint) if self.folder.best_checkpoint.is_file() else None,
            "best_worst_ratio": self.best_ratio,
            "seed": self.config.seed,
            "provenance": {**self.provenance, "ended": utc_now()},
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


def duration_text(seconds: float) -> str:
    """A duration as a person reads it: "45s", "12m30s", "3h05m" (rounded to the unit shown last)."""
    total = round(seconds)
    if total < 60:
        return f"{total}s"
    if total < 3600:
        minutes, secs = divmod(total, 60)
        return f"{minutes}m{secs:02d}s" if secs else f"{minutes}m"
    hours, minutes = divmod(round(seconds / 60), 60)
    return f"{hours}h{minutes:02d}m" if minutes else f"{hours}h"


def budget_shares(frames: int, frame_budget: int, elapsed: float, minutes: float) -> list[str]:
    """The status line's progress: the share of the frame budget done, and of the time limit when one is set
    (`minutes` 0: none), for the run stops at whichever it reaches first."""
    parts = [f"frames {frames:,}/{frame_budget:,} ({100 * frames / frame_budget:.1f}%)"]
    if minutes > 0:
        limit = minutes * 60
        parts.append(f"time {duration_text(elapsed)}/{duration_text(limit)} ({100 * elapsed / limit:.1f}%)")
    return parts


def eta_text(frames: int, frame_budget: int, elapsed: float, minutes: float, fps: float) -> str:
    """How long until the frame budget at `fps`, or until the time limit when that comes first: "eta 41m",
    "eta 18m (time limit)"; "eta -" when neither can be foreseen (no frames lately and no time limit)."""
    if frames >= frame_budget:
        return "eta 0s"
    to_budget = (frame_budget - frames) / fps if fps > 0 and math.isfinite(fps) else math.inf
    to_limit = max(minutes * 60 - elapsed, 0.0) if minutes > 0 else math.inf
    if to_limit < to_budget:
        return f"eta {duration_text(to_limit)} (time limit)"
    return f"eta {duration_text(to_budget)}" if math.isfinite(to_budget) else "eta -"


ETA_WINDOW_SECONDS = 60.0  # the ETA's frame rate is over about this long: not the whole run, nor one interval


def recent_frame_rate(samples: list[tuple[float, int]], now: float, frames: int) -> float:
    """Frames per second over about the last ETA_WINDOW_SECONDS, so that the warm-up or the frames a resumed
    run starts with do not skew the ETA. `samples` holds (time, frames) at earlier calls, oldest first; this
    call adds its own and drops those the window no longer needs."""
    samples.append((now, frames))
    while len(samples) > 2 and now - samples[1][0] >= ETA_WINDOW_SECONDS:
        del samples[0]
    since, frames_then = samples[0]
    return (frames - frames_then) / (now - since) if now > since else 0.0


def summary_lines(summary: dict) -> list[str]:
    """What `usfnav train`, `learner` and `launch` print of a run's summary.json when it ends."""
    resumed_at = summary.get("resumed_at_frames")
    since = f" ({summary['frames'] - resumed_at:,} since --resume at {resumed_at:,})" if resumed_at else ""
    lines = [
        f"done ({summary['stopped']}): {summary['frames']:,} frames{since} in {summary['wall_seconds']:.0f} s "
        f"({summary['frames_per_second']:,.0f} frames/s), {summary['updates']:,} updates; checkpoint "
        f"{summary['checkpoint']}"
    ]
    if "policy_lag" in summary and summary["policy_lag"]["mean"] is not None:
        lag, latency = summary["policy_lag"], summary["weight_latency_ms"]
        reach = (
            f"; weights reach actors in {latency['p50']:.0f} ms (p50), {latency['p99']:.0f} ms (p99)" if latency else ""
        )
        lines.append(
            f"  policy lag min/mean/max {lag['min']:.0f}/{lag['mean']:.1f}/{lag['max']:.0f} versions; dropped "
            f"{sum(summary['dropped'].values())}, rejected {sum(summary['rejected'].values())}; "
            f"{summary['bytes_per_frame']:,.0f} bytes/frame received{reach}"
        )
    for task in summary["tasks"]:
        if task["episodes"]:
            lines.append(
                f"  {task['scene']}:{task['goal']}  mean length {task['mean_length_last_100']:.1f} over "
                f"{task['episodes']} episodes, shortest {task['mean_shortest_last_100']:.1f}"
            )
    return lines
