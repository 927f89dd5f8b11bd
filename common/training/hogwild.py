"""In-process A3C: Hogwild worker threads update one set of shared parameters with the shared RMSProp.

The same code runs the reference design (one task per worker, batch-1 acting, 5-step gradients) and
batched acting (many tasks per worker in the vector env, one gradient over t_max x B frames); only the
config differs. Workers are threads, as in the reference trainer: torch releases the GIL inside its
kernels, so two cores are kept busy, and parameters are shared without any copying between processes.
"""

from __future__ import annotations

import copy
import threading

import torch

from common.dashboard.trace import EnvTracer
from common.env.vector import VectorNavigationEnv
from common.logs import reason
from common.training.config import deal_tasks
from common.training.rollout import RolloutCollector
from common.training.state import TrainingState


class HogwildTrainer(TrainingState):
    errors: list[BaseException]
    interrupted = False
    envs: list[VectorNavigationEnv]  # each worker's, once it has made it

    def curriculum_radii(self) -> dict[tuple[int, int], int]:
        """Workers that share a task each widen its radius on their own episodes: the widest is saved (and none
        narrower than the radius resumed from)."""
        radii = dict(self.resumed_radii)
        for env in list(self.envs):
            for task, radius in env.curriculum_radii().items():
                radii[task] = max(radius, radii.get(task, 0))
        return radii

    def worker_tasks(self, index: int) -> list[tuple[int, int]]:
        """The tasks of worker `index`'s envs. Without tasks_per_worker, the workers deal the run's tasks out in
        turn, so that every task has an env even when one worker has fewer envs than there are tasks."""
        cfg, envs = self.config, self.config.envs_per_worker  # the config holds it at 1 or more
        if cfg.tasks_per_worker:
            mine = deal_tasks(self.tasks, index, cfg.tasks_per_worker)
            return [mine[k % len(mine)] for k in range(envs)]
        return deal_tasks(self.tasks, index, envs)

    def warn_of_goals_without_envs(self) -> None:
        """One warning line when some of the run's goals get no env, since they are never trained on."""
        cfg = self.config
        dealt = {task for index in range(cfg.workers) for task in self.worker_tasks(index)}
        goals = set(self.tasks)
        if len(dealt) < len(goals):
            self.log.warning(
                f"warning: {len(goals) - len(dealt)} of the run's {len(goals)} goals get no env, so they are never "
                f"trained on ({cfg.workers} workers x {cfg.envs_per_worker} envs"
                + (f", {cfg.tasks_per_worker} tasks per worker" if cfg.tasks_per_worker else "")
                + "); raise envs_per_worker or workers, or train on fewer goals"
            )

    def run_worker(self, index: int) -> None:
        try:
            self._work(index)
        except KeyboardInterrupt:
            self.interrupted = True
            self.end("interrupted")
        except BaseException as exc:  # surface a worker's crash in the main thread
            self.errors.append(exc)
            self.end(f"error: {reason(exc)}")

    def _work(self, index: int) -> None:
        cfg = self.config
        env = VectorNavigationEnv(
            self.scenes,
            self.worker_tasks(index),
            history=cfg.history,
            max_episode_steps=cfg.max_episode_steps,
            time_limit_terminal=cfg.time_limit_terminal,
            input_tables=self.input_tables,
            start_curriculum=cfg.start_curriculum,
        )
        env.resume_curriculum(self.resumed_radii)
        self.envs.append(env)
        # a lone worker acts and learns on the shared parameters themselves: a copy would only cost time
        local = self.net if cfg.workers == 1 else copy.deepcopy(self.net)
        local.train()
        collector = RolloutCollector(
            env, local, cfg, self.device, seed=cfg.seed * 1000 + index * env.num_envs, on_episode=self.record_episode
        )
        if index == 0 and cfg.dashboard and cfg.trace_envs:
            tracer = EnvTracer(self.telemetry.recorder, env, self.scenes, "worker-0", cfg.trace_envs, cfg.image_every)
            self.telemetry.add_views(tracer.views)
            collector.on_step = tracer.step
        while not self.stop.is_set():
            self.sync(local)
            self.learn(local, collector.collect(self.updates), collector.table)

    def run(self) -> dict:
        """Train until the frame budget, the time limit, the target or Ctrl-C; returns the summary."""
        cfg = self.config
        self.errors, self.envs = [], []
        self.begin(self.folder.default_run_name, "127.0.0.1")
        self.log.info(
            f"training {cfg.agent} on {len(self.tasks)} tasks in {len(self.scenes)} scenes with {cfg.workers} workers "
            f"x {cfg.envs_per_worker} envs; run folder {self.folder.path}"
        )
        self.warn_of_goals_without_envs()
        torch.set_num_threads(max(1, (torch.get_num_threads() or 1) // cfg.workers))
        start_frames, start = self.start_clock()
        monitor = threading.Thread(target=self.monitor, args=(start,), name="monitor", daemon=True)
        threads = [
            threading.Thread(target=self.run_worker, args=(i,), name=f"hogwild-{i}", daemon=True)
            for i in range(1, cfg.workers)
        ]
        monitor.start()
        for t in threads:
            t.start()
        self.run_worker(0)  # torch runs fastest from the main thread, so one worker lives there
        for t in threads:
            t.join()
        monitor.join()
        if self.errors:
            self.fail(start_frames, start)
            raise self.errors[0]
        if self.interrupted:
            self.log.info("interrupted: saving a checkpoint")
        return self.finish(start_frames, start)
