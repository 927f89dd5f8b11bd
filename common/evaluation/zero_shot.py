"""Zero-shot evaluation (thesis Tables 4.3, 7.1, 8.1; docs/evaluation.md): how often an agent reaches goals,
trained on or never seen, from random starts within a step cap.

Episodes run batched: one vector env holds up to `batch` episodes, each with its own (scene, goal) and a
fixed start, and one forward pass acts for every episode still running. An episode counts once, from its
start to the goal or the cap; the env's automatic reset after that is ignored.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from common.env.goal_split import HELDOUT, SPLIT_SEED, THESIS, check_split, heldout_goals, heldout_tasks
from common.env.rules import valid_starts
from common.env.vector import VectorNavigationEnv
from common.run_folder import CHECKPOINT, write_json_atomically, write_text_atomically
from common.scenes.format import NUM_ACTIONS, Scene
from common.training.checkpoint import load_training_checkpoint
from common.training.state import build_agent, pick_device

# acts for the running episodes: (env, observation ids (B, H), running mask (B,)) -> actions (B,)
Policy = Callable[[VectorNavigationEnv, np.ndarray, np.ndarray], np.ndarray]
SUMMARY = "summary.json"  # in a protocol's output folder, beside episodes.csv, goals.csv and table.md
TABLE = "table.md"
# summary.json's keys besides its scenes and "overall": the goal split its figures are on, and the random
# walk's figures on the same episodes
SPLIT, SPLIT_SEED_KEY, RANDOM_WALK = "split", "split_seed", "random_walk"
LOG = logging.getLogger("usfnav.zero_shot")


@dataclasses.dataclass(frozen=True)
class ZeroShotOptions:
    """How the protocol runs (`usfnav eval zero-shot` and `usfnav report` options of the same names)."""

    goals_per_scene: int = 0  # a seeded sample of this many goal states per scene (0: every state)
    episodes: int = 10  # random starts per goal
    max_steps: int = 500  # the step cap; reaching the goal within it is a success
    greedy: bool = False  # argmax actions instead of sampling
    batch: int = 1024  # episodes per vector env (one forward pass)
    seed: int = 0  # starts, goal sample and action sampling
    split: str = THESIS  # the goals reported as unseen, one of GOAL_SPLITS (docs/evaluation.md)

    def __post_init__(self) -> None:
        check_split(self.split)


@dataclasses.dataclass
class Episode:
    scene: str
    goal: int
    training_goal: bool
    start: int
    shortest: int
    success: bool
    length: int
    collisions: int

    @property
    def spl(self) -> float:
        """Success weighted by (shortest path / max(taken, shortest)), Anderson et al. 2018."""
        return float(self.success) * self.shortest / max(self.length, self.shortest)


class NetworkPolicy:
    """A trained agent acting with sampled (the protocol's default) or greedy actions."""

    def __init__(self, net: torch.nn.Module, device: torch.device, greedy: bool = False, seed: int = 0):
        self.net, self.device, self.greedy = net.eval(), device, greedy
        self.generator = torch.Generator().manual_seed(seed)
        self._env: VectorNavigationEnv | None = None

    def __call__(self, env: VectorNavigationEnv, ids: np.ndarray, running: np.ndarray) -> np.ndarray:
        if env is not self._env:  # a new batch: encode its goals once, not at every step
            self._env = env
            with torch.no_grad():
                self.goal_code = self.net.encode_goal(torch.from_numpy(env.features(env.goal_ids())).to(self.device))
            self.scene = torch.from_numpy(env.scene_index).to(self.device)
        actions = np.zeros(env.num_envs, dtype=np.int64)
        rows = np.flatnonzero(running)
        index = torch.from_numpy(rows).to(self.device)
        with torch.no_grad():
            state = torch.from_numpy(env.features(ids[rows])).to(self.device)
            logits = (
                self.net(state, None, self.scene[index], tuple(code[index] for code in self.goal_code))
                .logits.float()
                .cpu()
            )
        if self.greedy:
            actions[rows] = logits.argmax(dim=1).numpy()
        else:
            actions[rows] = (
                torch.multinomial(torch.softmax(logits, dim=1), 1, generator=self.generator).squeeze(1).numpy()
            )
        return actions


def expert_policy(env: VectorNavigationEnv, ids: np.ndarray, running: np.ndarray) -> np.ndarray:
    return np.maximum(env.expert_actions(), 0)  # -1 only at the goal, where nothing runs


def random_policy(seed: int = 0) -> Policy:
    rng = np.random.default_rng(seed)
    return lambda env, ids, running: rng.integers(0, NUM_ACTIONS, env.num_envs)


def episode_plan(
    scenes: Sequence[Scene], goals: Iterable[tuple[int, int]], episodes_per_goal: int, seed: int
) -> list[tuple[int, int, int]]:
    """(scene, goal, start) triples: `episodes_per_goal` uniform starts per goal, fixed by `seed` and the goal
    alone, so every agent is evaluated from the same starts of a goal, whatever other goals it is evaluated
    on (checkpoints with different training goals among them). Goals nobody can reach are left out."""
    plan = []
    for s, g in goals:
        starts = valid_starts(scenes[s].distance[:, g])
        if len(starts):
            rng = np.random.default_rng([seed, s, g])
            plan += [(s, g, int(start)) for start in rng.choice(starts, episodes_per_goal)]
    return plan


def run_episodes(
    scenes: Sequence[Scene],
    policy: Policy,
    plan: Sequence[tuple[int, int, int]],
    training_goals: set[tuple[int, int]],
    history: int,
    max_steps: int = 500,
    batch: int = 1024,
    input_tables: Sequence[np.ndarray] | None = None,
    progress: bool = True,
) -> list[Episode]:
    episodes: list[Episode] = []
    bar = tqdm(total=len(plan), desc="zero-shot episodes", unit="ep", disable=not progress, mininterval=1.0)
    for first in range(0, len(plan), batch):
        chunk = plan[first : first + batch]
        env = VectorNavigationEnv(
            scenes,
            [(s, g) for s, g, _ in chunk],
            history=history,
            reward="evaluation",
            max_episode_steps=max_steps,  # a cut episode ends as a failure, truncated or terminal alike
            input_tables=input_tables,
        )
        starts = np.array([env.offsets[s] + start for s, _, start in chunk])
        ids, info = env.reset_to(starts)
        shortest = info["distance"].copy()
        running = np.ones(env.num_envs, dtype=bool)
        success = np.zeros(env.num_envs, dtype=bool)
        length = np.zeros(env.num_envs, dtype=np.int64)
        collisions = np.zeros(env.num_envs, dtype=np.int64)
        while running.any():
            ids, _, terminated, truncated, info = env.step(policy(env, ids, running))
            collisions += info["collided"] & running
            ended = (terminated | truncated) & running
            if ended.any():
                success[ended] = info["final_state"][ended] == env.goal[ended]
                length[ended] = info["episode_length"][ended]
                running &= ~ended
                bar.update(int(ended.sum()))
        for i, (s, g, start) in enumerate(chunk):
            episodes.append(
                Episode(
                    scenes[s].name,
                    g,
                    (s, g) in training_goals,
                    start,
                    int(shortest[i]),
                    bool(success[i]),
                    int(length[i]),
                    int(collisions[i]),
                )
            )
    bar.close()
    return episodes


def summarise(episodes: Sequence[Episode]) -> dict:
    """Success rate, mean length, SPL and collisions per scene and overall, for all, training and unseen goals."""

    def stats(group: list[Episode]) -> dict | None:
        if not group:
            return None
        return {
            "episodes": len(group),
            "goals": len({(e.scene, e.goal) for e in group}),
            "success_rate": float(np.mean([e.success for e in group])),
            "mean_length": float(np.mean([e.length for e in group])),
            "spl": float(np.mean([e.spl for e in group])),
            "collisions_per_episode": float(np.mean([e.collisions for e in group])),
        }

    by_scene = collections.defaultdict(list)
    for e in episodes:
        by_scene[e.scene].append(e)
    result = {}
    for scene, group in [*sorted(by_scene.items()), ("overall", list(episodes))]:
        result[scene] = {
            "all": stats(group),
            "training": stats([e for e in group if e.training_goal]),
            "unseen": stats([e for e in group if not e.training_goal]),
        }
    return result


def scene_figures(summary: dict) -> dict:
    """A summary's figures per scene and "overall", without the split it names or the random walk's."""
    return {key: value for key, value in summary.items() if key not in (SPLIT, SPLIT_SEED_KEY, RANDOM_WALK)}


def split_words(split: str) -> str:
    """How tables name a goal split."""
    if split == HELDOUT:
        return f"held-out-goal split (seed {SPLIT_SEED}): unseen goals are the held-out evaluation goals"
    return "thesis split: unseen goals are every state the run did not train on"


def markdown_table(summary: dict, title: str) -> str:
    """Scenes as columns, like the thesis's Table 7.1; the random walk's rows below the agent's when the
    summary holds them."""
    columns = list(scene_figures(summary))

    def cell(figures: dict, scene: str, split: str, key: str, percent: bool = False) -> str:
        value = figures[scene][split]
        if value is None:
            return "-"
        return f"{100 * value[key]:.1f}%" if percent else f"{value[key]:.2f}"

    rows = [
        ("success, all goals", "all", "success_rate", True),
        ("success, training goals", "training", "success_rate", True),
        ("success, unseen goals", "unseen", "success_rate", True),
        ("mean episode length", "all", "mean_length", False),
        ("SPL", "all", "spl", False),
        ("collisions per episode", "all", "collisions_per_episode", False),
    ]
    sources = [("", summary)]
    if RANDOM_WALK in summary:
        sources.append(("random walk: ", summary[RANDOM_WALK]))
    lines = [f"**{title}**", "", "| | " + " | ".join(columns) + " |", "|---|" + "---|" * len(columns)]
    lines += [
        "| " + prefix + name + " | " + " | ".join(cell(figures, c, split, key, pct) for c in columns) + " |"
        for prefix, figures in sources
        for name, split, key, pct in rows[: None if not prefix else 5]
    ]
    episodes = summary["overall"]["all"]
    lines += ["", f"{episodes['episodes']:,} episodes over {episodes['goals']:,} goals; {split_words(summary[SPLIT])}."]
    if RANDOM_WALK in summary:
        lines.append("The random walk acted on the same episodes: the same starts and goals.")
    return "\n".join(lines) + "\n"


def write_outputs(episodes: Sequence[Episode], summary: dict, out: Path, title: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "episodes.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["scene", "goal", "training_goal", "start", "shortest_path", "success", "length", "spl", "collisions"]
        )
        for e in episodes:
            writer.writerow(
                [
                    e.scene,
                    e.goal,
                    int(e.training_goal),
                    e.start,
                    e.shortest,
                    int(e.success),
                    e.length,
                    f"{e.spl:.4f}",
                    e.collisions,
                ]
            )
    per_goal = collections.defaultdict(list)
    for e in episodes:
        per_goal[(e.scene, e.goal, e.training_goal)].append(e)
    with open(out / "goals.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "scene",
                "goal",
                "training_goal",
                "episodes",
                "success_rate",
                "mean_length",
                "spl",
                "collisions_per_episode",
            ]
        )
        for (scene, goal, training), group in per_goal.items():
            writer.writerow(
                [
                    scene,
                    goal,
                    int(training),
                    len(group),
                    f"{np.mean([e.success for e in group]):.4f}",
                    f"{np.mean([e.length for e in group]):.2f}",
                    f"{np.mean([e.spl for e in group]):.4f}",
                    f"{np.mean([e.collisions for e in group]):.2f}",
                ]
            )
    # whole or not at all, for a report that reads them while another one writes the same folder
    write_text_atomically(out / TABLE, markdown_table(summary, title))
    write_json_atomically(out / SUMMARY, summary)


def load_policy(
    checkpoint: str | Path, scenes: Sequence[Scene], greedy: bool, seed: int
) -> tuple[NetworkPolicy, dict, list | None]:
    """The checkpoint's agent, checked against the scenes it must be evaluated on."""
    saved = load_training_checkpoint(checkpoint, scenes)
    device = pick_device(saved.config.device)
    net, tables = build_agent(saved.config, scenes, device)
    net.load_state_dict(saved.state["model"])
    return NetworkPolicy(net, device, greedy, seed), saved.state, tables


def label_of(checkpoint: str | Path) -> str:
    """A checkpoint's name in tables: its run folder's, or the file's for a loose checkpoint."""
    path = Path(checkpoint).resolve()
    return path.parent.name if path.name == CHECKPOINT else path.stem


def zero_shot_goals(
    scenes: Sequence[Scene],
    goals_per_scene: int,
    seed: int,
    keep: Sequence[tuple[int, int]] = (),
    split: str = THESIS,
) -> list[tuple[int, int]]:
    """Every state of every scene (the thesis split) or its held-out evaluation goals (the held-out split),
    or a seeded sample of `goals_per_scene` of them per scene. The `keep` goals (the training goals) are
    held too, which a small sample would otherwise miss, so that training and unseen goals are both
    reported; where a scene has more of them than `goals_per_scene` (a run trained on a whole training
    split), a seeded sample of that many."""
    rng = np.random.default_rng(seed)
    goals = []
    for index, scene in enumerate(scenes):
        states = np.array(sorted(heldout_goals(scene))) if split == HELDOUT else np.arange(scene.num_states)
        if goals_per_scene and goals_per_scene < len(states):
            states = rng.choice(states, goals_per_scene, replace=False)
        kept = np.array(sorted(g for s, g in keep if s == index), dtype=int)
        if goals_per_scene and goals_per_scene < len(kept):
            kept = rng.choice(kept, goals_per_scene, replace=False)
        goals += [(index, int(g)) for g in np.union1d(states, kept)]
    return goals


def evaluate_policy(
    scenes: Sequence[Scene],
    policy: Policy,
    training: Sequence[tuple[int, int]],
    history: int,
    tables: list | None,
    out: Path,
    title: str,
    options: ZeroShotOptions,
    progress: bool = True,
    floor: dict | None = None,
) -> dict:
    """The protocol's episodes for one policy; writes its files to `out` and returns the summary, which
    names the goal split and holds `floor` (the random walk's summary on the same episodes) when given."""
    goals = zero_shot_goals(scenes, options.goals_per_scene, options.seed, training, options.split)
    plan = episode_plan(scenes, goals, options.episodes, options.seed)
    result = run_episodes(
        scenes, policy, plan, set(training), history, options.max_steps, options.batch, tables, progress
    )
    summary = {
        SPLIT: options.split,
        SPLIT_SEED_KEY: SPLIT_SEED if options.split == HELDOUT else None,
        **summarise(result),
        **({RANDOM_WALK: scene_figures(floor)} if floor is not None else {}),
    }
    write_outputs(result, summary, out, title)
    return summary


def _warn_of_a_run_without_the_split(
    label: str, state: dict, scenes: Sequence[Scene], training: Sequence[tuple[int, int]]
) -> None:
    if state["config"].get("goal_split", THESIS) == HELDOUT:
        return
    leaked = len(heldout_tasks(scenes, training))
    LOG.warning(
        f'zero-shot: {label} was trained without the held-out split (goal_split = "thesis"): {leaked} of its '
        f"{len(training)} training goals are held-out goals, reported as training goals and not as unseen ones"
    )


def zero_shot(
    checkpoint: str | Path,
    scenes: Sequence[Scene],
    out: Path,
    options: ZeroShotOptions = ZeroShotOptions(),
    progress: bool = True,
    random_walk: bool = True,
) -> tuple[dict, str]:
    """Run the zero-shot protocol on a checkpoint and write its files; returns the summary and the table.
    With `random_walk`, the random walk first acts on the same episodes (its files go to OUT/random) and its
    figures stand beside the agent's."""
    policy, state, tables = load_policy(checkpoint, scenes, options.greedy, options.seed)
    actions = "greedy" if options.greedy else "sampled"
    title = (
        f"Zero-shot, {state['agent']} ({label_of(checkpoint)}), {actions} actions, {options.max_steps}-step cap, "
        f"{options.split} goal split"
    )
    training = [tuple(t) for t in state["tasks"]]
    if options.split == HELDOUT:
        _warn_of_a_run_without_the_split(label_of(checkpoint), state, scenes, training)
    history = state["config"]["history"]
    floor = random_zero_shot(scenes, training, out / "random", options, progress) if random_walk else None
    summary = evaluate_policy(scenes, policy, training, history, tables, out, title, options, progress, floor)
    return summary, markdown_table(summary, title)


def random_zero_shot(
    scenes: Sequence[Scene],
    training: Sequence[tuple[int, int]],
    out: Path,
    options: ZeroShotOptions = ZeroShotOptions(),
    progress: bool = True,
) -> dict:
    """The floor every agent must clear: uniformly random actions on the episodes the agents get."""
    title = f"Zero-shot, uniformly random actions, {options.max_steps}-step cap, {options.split} goal split"
    return evaluate_policy(scenes, random_policy(options.seed), training, 1, None, out, title, options, progress)
