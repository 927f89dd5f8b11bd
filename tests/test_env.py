"""The navigation rules (common/env/rules.py), the expert, and agreement between single and vector envs."""

from __future__ import annotations

import functools
import itertools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence
from gymnasium.utils.passive_env_checker import data_shares_objects
from hypothesis import given, settings
from hypothesis import strategies as st

import common.env  # noqa: F401  registers usfnav/Navigation-v0
from common.env.curriculum import FIRST_RADIUS
from common.env.expert import ShortestPathExpert
from common.env.navigation import NavigationEnv
from common.env.vector import VectorNavigationEnv
from common.scenes.format import load_scene
from tests.conftest import write_dump


@pytest.fixture(params=["tiny", "public"])
def scene_path(request, tiny_path, public_dump):
    return tiny_path if request.param == "tiny" else public_dump


def test_registered_env_passes_the_gymnasium_checker(scene_path):
    env = gym.make("usfnav/Navigation-v0", scene_path=str(scene_path), goal=5)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    scene = load_scene(scene_path)
    assert obs["state"].shape == (4, scene.feature_dim)
    np.testing.assert_array_equal(obs["goal"], np.repeat(scene.features[5, 0][None], 4, axis=0))
    assert set(info) >= {"collided", "distance", "location", "rotation"}


def test_reset_starts_only_where_the_goal_is_reachable(public_dump):
    scene = load_scene(public_dump)
    goal = 0
    env = NavigationEnv(public_dump, goal)
    starts = {env.reset(seed=s)[1]["state"] for s in range(400)}
    allowed = set(np.flatnonzero(scene.distance[:, goal] > 0).tolist())
    assert starts <= allowed and len(starts) > 0.8 * len(allowed)
    assert goal not in starts
    island = set(range(scene.num_states - 4, scene.num_states))  # spd -1 or 1000 to the goal
    assert not starts & island


def test_history_collisions_rewards_and_terminal(public_dump):
    scene = load_scene(public_dump)
    blocked = int(np.argwhere(scene.graph[:, 0] == -1)[0, 0])
    goal = int(scene.graph[blocked, 1])  # one right turn away
    for reward, collision_reward, goal_reward in (("training", -0.01, 1.0), ("evaluation", -0.1, 10.0)):
        env = NavigationEnv(public_dump, goal, reward=reward)
        obs, _ = env.reset(seed=0, options={"start": blocked})
        np.testing.assert_array_equal(obs["state"], np.repeat(scene.features[blocked, 0][None], 4, axis=0))
        obs, r, terminated, truncated, info = env.step(0)  # into the wall
        assert info["collided"] and info["state"] == blocked and r == pytest.approx(collision_reward)
        assert not terminated and not truncated
        obs, r, terminated, _, info = env.step(1)
        assert terminated and r == pytest.approx(goal_reward) and info["distance"] == 0
        np.testing.assert_array_equal(obs["state"][-1], scene.features[goal, 0])  # newest frame last
        np.testing.assert_array_equal(obs["state"][:3], np.repeat(scene.features[blocked, 0][None], 3, axis=0))


def test_time_limit_is_a_truncation_by_default_and_terminal_on_request(tiny_path):
    scene = load_scene(tiny_path)
    goal = 0
    start = int(np.flatnonzero(scene.distance[:, goal] > 3)[0])
    for terminal in (None, True, False):
        chosen = {} if terminal is None else {"time_limit_terminal": terminal}
        env = NavigationEnv(tiny_path, goal, max_episode_steps=3, **chosen)
        env.reset(seed=0, options={"start": start})
        steps = [env.step(1) for _ in range(3)]  # turning in place never reaches the goal
        assert [s[2:4] for s in steps[:2]] == [(False, False), (False, False)]
        assert steps[2][2:4] == ((True, False) if terminal else (False, True))
        assert [s[4]["time_limit"] for s in steps] == [False, False, True]
    assert NavigationEnv(tiny_path, goal).max_episode_steps == 5000
    vector = VectorNavigationEnv([scene], [(0, goal)], max_episode_steps=3)
    vector.reset_to(np.array([start]))
    *_, terminated, truncated, info = [vector.step(np.array([1])) for _ in range(3)][-1]
    assert (terminated[0], truncated[0], info["time_limit"][0]) == (False, True, True)


def test_bad_arguments_are_clear(tiny_path):
    with pytest.raises(ValueError, match="goal 999"):
        NavigationEnv(tiny_path, 999)
    with pytest.raises(ValueError, match="reward scheme"):
        NavigationEnv(tiny_path, 0, reward="shaped")
    env = NavigationEnv(tiny_path, 0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action 7"):
        env.step(7)
    scene = load_scene(tiny_path)
    vec = VectorNavigationEnv([scene], [(0, g) for g in scene.training_goals])
    vec.reset(seed=0)
    state = vec.state.copy()
    for bad in ([-1, 0, 0, 0, 0], [0, 0, 0, 0, 4], [0, 0]):
        with pytest.raises(ValueError, match=r"actions: expected 5 integers in \[0, 4\)"):
            vec.step(np.array(bad))
    np.testing.assert_array_equal(vec.state, state)  # a refused step moves nothing


def test_expert_reaches_every_goal_from_every_start_in_exactly_spd_steps(scene_path):
    scene = load_scene(scene_path)
    expert = ShortestPathExpert(scene)
    pairs = np.argwhere(scene.distance > 0)
    states, goals = pairs[:, 0].copy(), pairs[:, 1]
    steps = np.zeros(len(pairs), dtype=np.int64)
    active = np.ones(len(pairs), dtype=bool)
    for _ in range(int(scene.distance.max()) + 1):  # vectorised walk over all pairs at once
        actions = expert.actions(states[active], goals[active])
        assert (actions >= 0).all()
        states[active] = scene.graph[states[active], actions]
        steps[active] += 1
        active &= states != goals
        if not active.any():
            break
    assert not active.any()
    np.testing.assert_array_equal(steps, scene.distance[pairs[:, 0], pairs[:, 1]])


def test_expert_inside_the_env_terminates_after_spd_steps(tiny_path):
    scene = load_scene(tiny_path)
    for goal in scene.training_goals:
        env = NavigationEnv(tiny_path, goal)
        for start in np.flatnonzero(scene.distance[:, goal] > 0):
            env.reset(options={"start": int(start)})
            for step in range(1, 100):  # noqa: B007  (read after the loop)
                *_, terminated, _, info = env.step(env.expert_action())
                if terminated:
                    break
            assert step == scene.distance[start, goal] and info["state"] == goal


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), actions=st.lists(st.integers(0, 3), min_size=1, max_size=200))
def test_env_transitions_match_the_graph(public_dump, seed, actions):
    scene = load_scene(public_dump)
    env = NavigationEnv(public_dump, goal=7)
    _, info = env.reset(seed=seed)
    state = info["state"]
    for a in actions:
        _, _, terminated, _, info = env.step(a)
        expected = scene.graph[state, a] if scene.graph[state, a] >= 0 else state
        assert info["state"] == expected and info["collided"] == (scene.graph[state, a] < 0)
        assert info["distance"] == scene.distance[expected, 7]
        np.testing.assert_array_equal(info["location"], scene.location[expected])
        state = expected
        if terminated:
            state = env.reset()[1]["state"]


@pytest.fixture(scope="module")
def public_like_tiny(tmp_path_factory, public_arrays, tiny_path):
    """The public dump with features as wide as the generated scene's, so both fit one vector env."""
    dim = load_scene(tiny_path).feature_dim
    feats = np.random.default_rng(1).random((len(public_arrays["rotation"]), 10, dim), dtype=np.float32)
    return write_dump(tmp_path_factory.mktemp("wide") / "wide.h5", dict(public_arrays, resnet_feature=feats))


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    actions=st.lists(st.lists(st.integers(0, 3), min_size=6, max_size=6), min_size=1, max_size=120),
    limit=st.sampled_from([None, 7]),
    terminal=st.booleans(),
)
def test_vector_env_agrees_with_single_envs_step_for_step(tiny_path, public_like_tiny, seed, actions, limit, terminal):
    paths = [tiny_path, public_like_tiny]
    scenes = [load_scene(p) for p in paths]
    tasks = [(0, 0), (0, 5), (1, 3), (1, 0), (0, 5), (1, 20)]
    kwargs = dict(max_episode_steps=limit, time_limit_terminal=terminal)
    vec = VectorNavigationEnv(scenes, tasks, **kwargs)
    singles = [NavigationEnv(paths[s], g, **kwargs) for s, g in tasks]
    ids, vinfo = vec.reset(seed=seed)
    obs = [env.reset(seed=seed + i) for i, env in enumerate(singles)]
    for i, (o, info) in enumerate(obs):
        assert vec.local_state(vinfo["state"][i]) == info["state"]
        np.testing.assert_array_equal(vec.features(ids[i]), o["state"])
    for row in actions:
        ids, rewards, terminated, truncated, vinfo = vec.step(np.array(row))
        for i, env in enumerate(singles):
            o, r, term, trunc, info = env.step(row[i])
            assert (r, term, trunc) == (pytest.approx(rewards[i]), terminated[i], truncated[i])
            assert info["collided"] == vinfo["collided"][i]
            if term or trunc:
                assert vec.local_state(vinfo["final_state"][i]) == info["state"]
                o, info = env.reset()
            assert vec.local_state(vinfo["state"][i]) == info["state"]
            np.testing.assert_array_equal(vec.features(ids[i]), o["state"])
            np.testing.assert_array_equal(vec.features(vec.goal_ids()[i]), o["goal"])
    expert = ShortestPathExpert(scenes[0])
    local = vec.local_state(vec.state)
    for i, (s, g) in enumerate(tasks):
        if s == 0:
            assert vec.expert_actions()[i] == expert.action(local[i], g)


def test_start_curriculum_starts_near_the_goal_and_widens_to_every_start_as_the_agent_copes(tiny_path):
    scene = load_scene(tiny_path)
    goal = int(scene.training_goals[0])
    distance = scene.distance[:, goal]
    env = VectorNavigationEnv([scene], [(0, goal)] * 4, start_curriculum=True, max_episode_steps=50)
    _, info = env.reset(seed=0)
    starts = list(info["state"])

    def run(policy, steps: int) -> list[bool]:
        flags = []
        for _ in range(steps):
            _, _, _, _, info = env.step(policy())
            if "curriculum" in info:
                ended = info["episode_length"] > 0
                flags += info["curriculum"][ended].tolist()
                starts.extend(info["state"][ended].tolist())
        return flags

    # turning on the spot never gets there: the starts stay within the first radius, every episode marked
    turning = run(lambda: np.ones(4, dtype=np.int64), 500)
    assert len(turning) >= 4 * 9 and all(turning)  # cut at 50 steps: at least 9 episodes per env
    assert max(distance[starts]) <= FIRST_RADIUS and env.curriculum.completed_rows() == 0
    # the expert copes: the radius grows until the starts are the scene's own, and episodes are no longer marked
    starts.clear()
    flags = run(env.expert_actions, 3000)
    assert env.curriculum.completed_rows() == 1
    assert flags[0] and not flags[-1]
    assert max(distance[starts]) == distance.max() and min(distance[starts]) >= 1


@pytest.fixture
def two_scene_vector(tiny_path, public_like_tiny):
    """Six tasks over two scenes, with a short time limit so episodes are cut as well as finished."""
    paths = [tiny_path, public_like_tiny]
    tasks = [(0, 0), (0, 5), (1, 3), (1, 0), (0, 5), (1, 20)]
    return paths, tasks, lambda **kwargs: VectorNavigationEnv([load_scene(p) for p in paths], tasks, **kwargs)


def test_vector_env_keeps_the_gymnasium_vector_env_contract(two_scene_vector):
    _, tasks, make = two_scene_vector
    env = make(max_episode_steps=7)
    assert isinstance(env, gym.vector.VectorEnv) and env.num_envs == len(tasks)
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    assert env.single_action_space == gym.spaces.Discrete(4)
    assert env.action_space == gym.vector.utils.batch_space(env.single_action_space, len(tasks))
    assert env.single_observation_space.shape == (4,) and env.single_observation_space.dtype == np.int64
    assert env.observation_space == gym.vector.utils.batch_space(env.single_observation_space, len(tasks))
    ids, info = env.reset(seed=3)
    assert ids in env.observation_space and isinstance(info, dict)
    env.action_space.seed(3)
    calls, reached, cut = [(ids, info)], 0, 0
    for _ in range(60):
        ids, rewards, terminated, truncated, info = env.step(env.action_space.sample())
        calls.append((ids, info))
        assert ids in env.observation_space
        for values in (rewards, terminated, truncated):
            assert isinstance(values, np.ndarray) and values.shape == (len(tasks),)
        assert terminated.dtype == truncated.dtype == np.bool_ and not (terminated & truncated).any()
        if "final_obs" in info:
            done = terminated | truncated
            np.testing.assert_array_equal(info["_final_obs"], done)
            for row in np.flatnonzero(done):
                final = info["final_obs"][row]
                assert final in env.single_observation_space and final[-1] == info["final_state"][row]
                if terminated[row]:  # the ended episode's last ids, not the new one's: no episode starts at its goal
                    assert final[-1] == env.goal[row] != ids[row, -1]
        reached, cut = reached + int(terminated.sum()), cut + int(truncated.sum())
    assert reached > 0 and reached + cut >= len(tasks) * (60 // 7)  # an episode ends every 7 steps at the latest
    for (ids_1, info_1), (ids_2, info_2) in itertools.combinations(calls, 2):  # users keep what they are given
        assert not data_shares_objects(ids_1, ids_2) and not data_shares_objects(info_1, info_2)
    env.close()
    assert env.closed
    env.close()  # closing twice is allowed


@pytest.mark.parametrize("terminal", [False, True])
def test_vector_env_matches_gymnasiums_same_step_sync_vector_env_of_single_envs(two_scene_vector, terminal):
    """gymnasium's own SyncVectorEnv over single envs, in SAME_STEP autoreset mode and reset with seed (so task
    i is seeded seed + i): the same observations, rewards, terminations, truncations and final observations,
    and gymnasium's episode statistics wrapper counts the same episodes."""
    paths, tasks, make = two_scene_vector
    kwargs = dict(max_episode_steps=7, time_limit_terminal=terminal)
    ours = gym.wrappers.vector.RecordEpisodeStatistics(make(**kwargs))
    theirs = gym.vector.SyncVectorEnv(
        [functools.partial(NavigationEnv, paths[s], g, **kwargs) for s, g in tasks],
        observation_mode="different",  # the scenes' feature ranges differ
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    vec = ours.unwrapped
    ids, _ = ours.reset(seed=11)
    obs, _ = theirs.reset(seed=11)
    np.testing.assert_array_equal(vec.features(ids), obs["state"])
    actions = np.random.default_rng(11).integers(0, 4, size=(150, len(tasks)))
    cut = 0
    for row in actions:
        ids, rewards, terminated, truncated, info = ours.step(row)
        obs, their_rewards, their_terminated, their_truncated, their_info = theirs.step(row)
        np.testing.assert_array_equal(vec.features(ids), obs["state"])
        np.testing.assert_array_equal(vec.features(vec.goal_ids()), obs["goal"])
        np.testing.assert_allclose(rewards, their_rewards)
        np.testing.assert_array_equal(terminated, their_terminated)
        np.testing.assert_array_equal(truncated, their_truncated)
        np.testing.assert_array_equal(
            info.get("_final_obs", np.zeros(len(tasks), bool)), their_info.get("_final_obs", np.zeros(len(tasks), bool))
        )
        for i in np.flatnonzero(info.get("_final_obs", [])):
            np.testing.assert_array_equal(vec.features(info["final_obs"][i]), their_info["final_obs"][i]["state"])
        if "episode" in info:
            np.testing.assert_array_equal(info["episode"]["l"], info["episode_length"])
            np.testing.assert_allclose(info["episode"]["r"], info["episode_return"])
        cut += int(info["time_limit"].sum())
    assert cut > 0 and len(ours.length_queue) > len(tasks)
    ours.close()
    theirs.close()


def test_vector_env_reset_is_reproducible_by_seed_and_takes_fixed_starts(two_scene_vector):
    _, tasks, make = two_scene_vector
    actions = np.random.default_rng(0).integers(0, 4, size=(40, len(tasks)))

    def run(env, seed):
        outputs = [env.reset(seed=seed)]
        outputs += [env.step(row) for row in actions]
        return outputs

    first, second = make(max_episode_steps=7), make(max_episode_steps=7)
    assert data_equivalence(run(first, 5), run(second, 5), exact=True)
    assert data_equivalence(run(first, 5), run(first, 5), exact=True)  # reseeding the same env starts over
    assert not data_equivalence(run(first, 5), run(first, 6), exact=True)
    starts = np.array([first.offsets[s] + (1 if g != 1 else 2) for s, g in tasks])
    ids, info = first.reset(seed=5, options={"starts": starts})
    np.testing.assert_array_equal(ids[:, -1], starts)
    np.testing.assert_array_equal(info["state"], starts)
    with pytest.raises(ValueError, match="unknown reset options \\['start'\\]"):
        first.reset(options={"start": starts})
