"""In-process A3C: Hogwild worker threads update one set of shared parameters with the shared RMSProp.

The same code runs the reference design (one task per worker, batch-1 acting, 5-step gradients) and
batched acting (many tasks per worker in the vector env, one gradient over t_max x B frames); only the
config differs. Workers are threads, as in the reference trainer: torch releases the GIL inside its
kernels, so two cores are kept busy, and parameters are shared without any copying between processes.
"""

from __future__ import annotations

import collections
import copy
import json
import math
import threading
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from common.agents.losses import LossWeights, a3c_loss, discounted_returns, dual_ascent_beta, pretrained_successor_loss, successor_returns
from common.agents.networks import PRETRAINED_AGENTS, PretrainedSuccessor, UniversalSuccessor, build_network, input_tables
from common.agents.optim import SharedRMSProp, annealed_lr, clip_per_tensor
from common.env.vector import VectorNavigationEnv
from common.scenes.format import Scene
from common.training.checkpoint import load_checkpoint, save_checkpoint
from common.training.config import TrainConfig

EPISODE_WINDOW = 100


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class EpisodeLog:
    """Finished episodes per (scene, goal): what the status line and summary.json report."""

    def __init__(self):
        self.lock = threading.Lock()
        self.by_task: dict[tuple[str, int], collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=EPISODE_WINDOW))
        self.count = 0

    def add(self, scene: str, goal: int, length: int, shortest: int, reward: float, max_value: float) -> None:
        with self.lock:
            self.by_task[(scene, goal)].append((length, shortest, reward, max_value))
            self.count += 1

    def per_task(self) -> dict[tuple[str, int], tuple[int, float, float, float, float]]:
        """(scene, goal) -> (episodes in window, mean length, mean shortest path from the same starts,
        mean episode reward, mean of each episode's max value)."""
        with self.lock:
            return {k: (len(v), *(float(np.mean([e[i] for e in v])) for i in range(4))) for k, v in self.by_task.items() if v}

    def per_scene(self) -> dict[str, tuple[float, float]]:
        with self.lock:
            grouped = collections.defaultdict(list)
            for (scene, _), episodes in self.by_task.items():
                grouped[scene].extend(episodes)
            return {s: (float(np.mean([e[0] for e in v])), float(np.mean([e[1] for e in v]))) for s, v in grouped.items()}


class HogwildTrainer:
    def __init__(self, config: TrainConfig, scenes: Sequence[Scene], tasks: Sequence[tuple[int, int]], out: str | Path, resume: bool = False):
        self.config = config
        self.scenes = list(scenes)
        self.tasks = list(tasks)
        self.out = Path(out)
        self.device = pick_device(config.device)
        self.input_tables = input_tables(config.agent, self.scenes)
        feature_dim = self.input_tables[0].shape[1] if self.input_tables else self.scenes[0].feature_dim
        pretrained = load_checkpoint(config.pretrained) if config.agent in PRETRAINED_AGENTS and config.pretrained else None
        self.net = build_network(config.agent, feature_dim, config.history, len(self.scenes), pretrained).to(self.device)
        self.optimizer = SharedRMSProp(self.net.parameters(), config.rmsprop_alpha, config.rmsprop_eps)
        self.beta = 0.0  # the bottleneck's Lagrange multiplier: shared and saved, but never differentiated
        self.frames = 0
        self.updates = 0
        self.episodes = EpisodeLog()
        self.counter_lock = threading.Lock()
        self.stop = threading.Event()
        self.latest_losses: dict[str, float] = {}
        self.errors: list[BaseException] = []
        self.interrupted = False
        self.weights = LossWeights(config.entropy, config.value_weight, config.successor_coef, config.info_budget)
        if resume:
            self.restore(self.out / "checkpoint.pt")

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

    # --- the worker ----------------------------------------------------------------------------
    def worker_tasks(self, index: int) -> list[tuple[int, int]]:
        cfg = self.config
        if cfg.tasks_per_worker:
            mine = [self.tasks[(index * cfg.tasks_per_worker + k) % len(self.tasks)] for k in range(cfg.tasks_per_worker)]
        else:
            mine = self.tasks
        return [mine[k % len(mine)] for k in range(max(cfg.envs_per_worker, 1))]

    def run_worker(self, index: int) -> None:
        try:
            self._work(index)
        except KeyboardInterrupt:
            self.interrupted = True
            self.stop.set()
        except BaseException as exc:  # surface a worker's crash in the main thread
            self.errors.append(exc)
            self.stop.set()

    def _work(self, index: int) -> None:
        cfg, device = self.config, self.device
        env = VectorNavigationEnv(self.scenes, self.worker_tasks(index), history=cfg.history, max_episode_steps=cfg.max_episode_steps, time_limit_terminal=cfg.time_limit_terminal, input_tables=self.input_tables)
        local = copy.deepcopy(self.net)
        local.train()
        rng = torch.Generator().manual_seed(cfg.seed * 1000 + index)
        ids, info = env.reset(seed=cfg.seed * 1000 + index * env.num_envs)
        goal = torch.from_numpy(env.features(env.goal_ids())).to(device)
        scene = torch.from_numpy(env.scene_index).to(device)
        start_distance = info["distance"].copy()
        max_value = np.full(env.num_envs, -np.inf)
        features = lambda ids_: torch.from_numpy(env.features(ids_)).to(device)  # noqa: E731
        successor = isinstance(local, (UniversalSuccessor, PretrainedSuccessor))

        while not self.stop.is_set():
            with torch.no_grad():  # sync the local copy with the shared parameters
                for lp, gp in zip(local.parameters(), self.net.parameters()):
                    lp.copy_(gp)
            states, actions, rewards, dones, next_ids = [], [], [], [], []
            for _ in range(cfg.t_max):
                x = features(ids)
                with torch.no_grad():
                    out = local(x, goal, scene)
                action = torch.multinomial(torch.softmax(out.logits.cpu(), dim=1), 1, generator=rng).squeeze(1)
                max_value = np.maximum(max_value, out.value.cpu().numpy())
                new_ids, reward, terminated, truncated, info = env.step(action.numpy())
                done = terminated | truncated
                after = new_ids.copy()
                if done.any():
                    after[done] = info["final_ids"][done]
                    for i in np.flatnonzero(done):
                        s, g = env.tasks[i]
                        self.episodes.add(self.scenes[s].name, g, int(info["episode_length"][i]), int(start_distance[i]), float(info["episode_return"][i]), float(max_value[i]))
                    start_distance[done] = info["distance"][done]
                    max_value[done] = -np.inf
                states.append(x)
                actions.append(action)
                rewards.append(torch.from_numpy(reward.astype(np.float32)))
                dones.append(torch.from_numpy(terminated.copy()))  # a truncated episode bootstraps below
                next_ids.append((after, truncated.copy()))
                ids = new_ids
                if env.num_envs == 1 and done[0]:
                    break  # the reference design ends a rollout at a terminal

            steps = len(states)
            rewards_t = torch.stack(rewards).to(device)
            done_t = torch.stack(dones).to(device)
            cut = torch.from_numpy(np.stack([t for _, t in next_ids])).to(device)
            with torch.no_grad():
                boot = local(features(ids), goal, scene)
                if successor or cut.any():  # phi of every next state, or values where an episode was cut
                    nxt = local(features(np.concatenate([n for n, _ in next_ids])), goal.repeat(steps, 1, 1), scene.repeat(steps))
            if cut.any():  # a time-limit truncation is not a terminal: bootstrap from the state it stopped in
                rewards_t = rewards_t + cfg.gamma * cut * nxt.value.view(steps, -1)
            returns = discounted_returns(rewards_t, done_t | cut, boot.value, cfg.gamma)
            sf_returns = None
            if successor:
                next_phi = nxt.phi.view(steps, env.num_envs, -1)
                next_phi = next_phi + cfg.gamma * cut[..., None] * nxt.psi.view(steps, env.num_envs, -1)
                sf_returns = successor_returns(next_phi, done_t | cut, boot.psi, cfg.gamma).flatten(0, 1)

            out = local(torch.cat(states), goal.repeat(steps, 1, 1), scene.repeat(steps))
            taken = torch.cat(actions).to(device)
            if isinstance(local, PretrainedSuccessor):
                hybrid = cfg.hybrid_lambda if local.hybrid else None
                loss = pretrained_successor_loss(out, taken, rewards_t.flatten(), nxt.phi, nxt.psi, done_t.flatten(), returns.flatten(), sf_returns, self.weights, cfg.gamma, hybrid)
            else:
                loss = a3c_loss(out, taken, returns.flatten(), self.weights, sf_returns, self.beta)
            local.zero_grad(set_to_none=True)
            loss.total.backward()
            grads = clip_per_tensor([p.grad for p in local.parameters()], cfg.grad_clip)
            self.optimizer.step(grads, annealed_lr(cfg.lr, self.frames, cfg.lr_anneal_frames))
            if loss.kl is not None:
                self.beta = dual_ascent_beta(self.beta, loss.kl.item(), cfg.info_budget, cfg.beta_step)
            with self.counter_lock:
                self.frames += steps * env.num_envs
                self.updates += 1
            self.latest_losses = loss.scalars()
            if self.frames >= cfg.frames:
                self.stop.set()

    # --- the run -------------------------------------------------------------------------------
    def reached_target(self) -> bool:
        """Every task's mean episode length over its last episodes is within target_ratio of optimal."""
        ratio, needed = self.config.target_ratio, self.config.target_min_episodes
        if ratio <= 0:
            return False
        per_task = self.episodes.per_task()
        keys = {(self.scenes[s].name, g) for s, g in self.tasks}
        return all(k in per_task and per_task[k][0] >= min(needed, EPISODE_WINDOW) and per_task[k][1] <= ratio * per_task[k][2] for k in keys)

    def status_line(self, fps: float) -> str:
        parts = [f"frames {self.frames:,}", f"{fps:,.0f} frames/s", f"updates {self.updates:,}"]
        for scene, (length, shortest) in sorted(self.episodes.per_scene().items()):
            parts.append(f"{scene} len {length:.1f} (shortest {shortest:.1f})")
        losses = self.latest_losses
        if losses:
            parts.append(f"entropy {losses['entropy']:.3f} loss pi {losses['policy_loss']:.3f} v {losses['value_loss']:.3f}" + (f" sf {losses['sf_loss']:.4f}" if losses["sf_loss"] else ""))
        if self.config.agent == "vusfa":
            parts.append(f"beta {self.beta:.2e} kl {losses.get('kl', float('nan')):.3f}")
        return " | ".join(parts)

    def _monitor(self, log, start: float) -> None:
        """Status lines, periodic checkpoints and the stopping rules, beside the workers."""
        cfg = self.config
        deadline = start + cfg.minutes * 60 if cfg.minutes else math.inf
        last_status, last_frames, last_checkpoint = start, self.frames, start
        while not self.stop.wait(0.2):
            now = time.perf_counter()
            if now >= deadline or self.reached_target():
                self.stop.set()
            if now - last_status >= cfg.status_seconds:
                log(self.status_line((self.frames - last_frames) / (now - last_status)))
                last_status, last_frames = now, self.frames
            if now - last_checkpoint >= cfg.checkpoint_seconds:
                self.checkpoint()
                last_checkpoint = now

    def run(self, log=print) -> dict:
        """Train until the frame budget, the time limit, the target or Ctrl-C; returns the summary."""
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(cfg.to_toml())
        torch.set_num_threads(max(1, (torch.get_num_threads() or 1) // cfg.workers))
        start_frames, start = self.frames, time.perf_counter()
        monitor = threading.Thread(target=self._monitor, args=(log, start), name="monitor", daemon=True)
        threads = [threading.Thread(target=self.run_worker, args=(i,), name=f"hogwild-{i}", daemon=True) for i in range(1, cfg.workers)]
        monitor.start()
        for t in threads:
            t.start()
        self.run_worker(0)  # torch runs fastest from the main thread, so one worker lives there
        for t in threads:
            t.join()
        monitor.join()
        if self.errors:
            raise self.errors[0]
        if self.interrupted:
            log("interrupted: saving a checkpoint")
        wall = time.perf_counter() - start
        path = self.checkpoint()
        summary = self.summary(wall, (self.frames - start_frames) / wall, path)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        log(self.status_line(summary["frames_per_second"]))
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
        return {"scene": scene, "goal": goal, "episodes": episodes, "mean_length_last_100": length, "mean_shortest_last_100": shortest, "mean_reward_last_100": reward, "mean_max_value_last_100": max_value}
