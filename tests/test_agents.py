"""The agents' learning rules against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.agents.losses import (
    LossTargets,
    LossWeights,
    a3c_loss,
    discounted_returns,
    dual_ascent_beta,
    successor_returns,
)
from common.agents.networks import AgentOutput, OmegaNetwork, StateAutoencoder
from common.agents.optim import SharedRMSProp, annealed_lr, clip_per_tensor
from common.agents.registry import AGENT_NAMES, AGENTS, FRAMES, AgentSpec, build_network
from common.training.checkpoint import load_checkpoint, save_checkpoint

GAMMA = 0.9


def test_n_step_return_three_steps_with_bootstrap():
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    done = torch.zeros(3, 1, dtype=torch.bool)
    returns = discounted_returns(rewards, done, torch.tensor([10.0]), GAMMA)
    # R2 = 2 + .9*10 = 11 ; R1 = 0 + .9*11 = 9.9 ; R0 = 1 + .9*9.9 = 9.91
    torch.testing.assert_close(returns[:, 0], torch.tensor([9.91, 9.9, 11.0]))


def test_n_step_return_three_steps_ending_in_a_terminal():
    rewards = torch.tensor([[-0.01], [-0.01], [1.0]])
    done = torch.tensor([[False], [False], [True]])
    returns = discounted_returns(rewards, done, torch.tensor([10.0]), GAMMA)  # bootstrap ignored
    # R2 = 1 ; R1 = -.01 + .9 = .89 ; R0 = -.01 + .9*.89 = .791
    torch.testing.assert_close(returns[:, 0], torch.tensor([0.791, 0.89, 1.0]))


def test_episode_end_inside_a_rollout_cuts_the_return():
    rewards = torch.tensor([[1.0], [5.0], [2.0]])
    done = torch.tensor([[True], [False], [False]])
    returns = discounted_returns(rewards, done, torch.tensor([10.0]), GAMMA)
    torch.testing.assert_close(returns[:, 0], torch.tensor([1.0, 5.0 + 0.9 * 11.0, 11.0]))


def test_successor_feature_return_three_steps():
    next_phi = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]]])  # phi(s1), phi(s2), phi(s3)
    psi_boot = torch.tensor([[2.0, 4.0]])
    open_end = successor_returns(next_phi, torch.zeros(3, 1, dtype=torch.bool), psi_boot, GAMMA)
    # R2 = [1,1] + .9*[2,4] = [2.8, 4.6] ; R1 = [0,1] + .9*R2 = [2.52, 5.14] ; R0 = [1,0] + .9*R1 = [3.268, 4.626]
    torch.testing.assert_close(open_end[:, 0], torch.tensor([[3.268, 4.626], [2.52, 5.14], [2.8, 4.6]]))
    terminal = successor_returns(next_phi, torch.tensor([[False], [False], [True]]), psi_boot, GAMMA)
    # the goal's phi is still counted at the terminal step: R2 = [1,1] ; R1 = [.9,1.9] ; R0 = [1.81,1.71]
    torch.testing.assert_close(terminal[:, 0], torch.tensor([[1.81, 1.71], [0.9, 1.9], [1.0, 1.0]]))


@pytest.mark.parametrize("agent", ["usf", "sfdp", "vusfa"])
def test_value_is_psi_dot_omega(agent):
    torch.manual_seed(0)
    net = build_network(agent, 16, 2, 2).eval()
    state, goal, scene = torch.randn(3, 2, 16), torch.randn(3, 2, 16), torch.tensor([0, 1, 1])
    out = net(state, goal, scene)
    code = net.gaussian(goal)[0] if agent == "vusfa" else net.encode(goal)
    torch.testing.assert_close(out.value, (out.psi * net.omega(code)).sum(dim=1))


@pytest.mark.parametrize("agent", ["sfdp", "vusfa"])
def test_no_policy_gradient_reaches_the_psi_head(agent):
    torch.manual_seed(0)
    net = build_network(agent, 16, 2, 1)
    out = net(torch.randn(4, 2, 16), torch.randn(4, 2, 16), torch.zeros(4, dtype=torch.long))
    policy_only = torch.log_softmax(out.logits, dim=1)[:, 0].sum()
    policy_only.backward()
    psi_head = net.branches[0].psi
    assert psi_head.weight.grad is None or torch.count_nonzero(psi_head.weight.grad) == 0
    assert net.branches[0].policy_hidden.weight.grad.abs().sum() > 0  # the policy itself did learn


def test_usf_policy_is_not_psi_dependent():
    net = build_network("usf", 16, 2, 1)
    assert not net.branches[0].psi_dependent_policy


def test_beta_dual_ascent_and_its_clamp():
    assert dual_ascent_beta(0.5, kl=0.7, info_budget=0.2, step=0.1) == pytest.approx(0.55)
    assert dual_ascent_beta(0.5, kl=0.1, info_budget=0.2, step=0.1) == pytest.approx(0.49)
    assert dual_ascent_beta(0.001, kl=0.0, info_budget=0.2, step=0.1) == 0.0  # clamped at 0


def test_beta_gets_no_gradient_but_weights_the_bottleneck():
    net = build_network("vusfa", 16, 1, 1)
    out = net(torch.randn(4, 1, 16), torch.randn(4, 1, 16), torch.zeros(4, dtype=torch.long))
    targets = {"actions": torch.zeros(4, dtype=torch.long), "returns": torch.zeros(4)}
    with_beta = a3c_loss(out, LossTargets(**targets, beta=2.0), LossWeights())
    without = a3c_loss(out, LossTargets(**targets, beta=0.0), LossWeights())
    torch.testing.assert_close(with_beta.total - without.total, 2.0 * (out.kl - 0.2))
    assert all(p is not None for p in net.parameters())  # beta is a float outside the parameters


def test_shared_rmsprop_step_by_hand():
    w = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = SharedRMSProp([w], alpha=0.99, eps=0.1)
    opt.step([torch.tensor([2.0, 0.5])], lr=0.1)
    # ms = .99*1 + .01*g^2 = [1.03, 0.9925] ; w -= .1*g/sqrt(ms+.1)
    torch.testing.assert_close(opt.square_avg[0], torch.tensor([1.03, 0.9925]))
    torch.testing.assert_close(w.detach(), torch.tensor([1.0 - 0.2 / 1.0630146, -2.0 - 0.05 / 1.0452272]))
    opt.step([None], lr=0.1)  # a branch without gradient is left alone
    torch.testing.assert_close(opt.square_avg[0], torch.tensor([1.03, 0.9925]))


def test_per_tensor_clipping():
    big, small = torch.tensor([30.0, 40.0]), torch.tensor([3.0, 4.0])  # norms 50 and 5
    clipped = clip_per_tensor([big, small, None], max_norm=40.0)
    torch.testing.assert_close(clipped[0], torch.tensor([24.0, 32.0]))
    torch.testing.assert_close(clipped[1], small)  # not by global norm: the small one is untouched
    assert clipped[2] is None


def test_learning_rate_anneals_linearly_to_zero():
    assert annealed_lr(7e-4, 0, 100) == pytest.approx(7e-4)
    assert annealed_lr(7e-4, 25, 100) == pytest.approx(5.25e-4)
    assert annealed_lr(7e-4, 150, 100) == 0.0


def random_pretrained(history: int) -> dict:
    return {
        "history": history,
        "autoencoder": StateAutoencoder(history).state_dict(),
        "omega": OmegaNetwork(history).state_dict(),
    }


@pytest.mark.parametrize("agent", AGENT_NAMES)
def test_checkpoint_round_trip_gives_identical_outputs(agent, tmp_path):
    dim = 110 * 110 if AGENTS[agent].inputs == FRAMES else 16
    torch.manual_seed(0)
    pretrained = random_pretrained(2) if AGENTS[agent].pretrained else None
    net = build_network(agent, dim, 2, 2, pretrained).eval()
    opt = SharedRMSProp(net.parameters())
    state, goal, scene = torch.rand(3, 2, dim), torch.rand(3, 2, dim), torch.tensor([0, 1, 0])
    out = net(state, goal, scene)
    out.logits.sum().backward()
    opt.step([p.grad for p in net.parameters()], lr=1e-3)
    path = save_checkpoint(
        tmp_path / "ckpt.pt", {"model": net.state_dict(), "optimizer": opt.state_dict(), "beta": 0.25, "frames": 7}
    )
    loaded = load_checkpoint(path)
    assert torch.load(path, weights_only=True)["frames"] == 7
    twin = build_network(agent, dim, 2, 2, random_pretrained(2) if pretrained else None).eval()
    twin.load_state_dict(loaded["model"])
    twin_opt = SharedRMSProp(twin.parameters())
    twin_opt.load_state_dict(loaded["optimizer"])
    for a, b in zip(net(state, goal, scene), twin(state, goal, scene)):
        if a is not None:
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(opt.square_avg, twin_opt.square_avg):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert loaded["beta"] == 0.25


def test_usf_ma_advantage_is_the_successor_td_error_through_omega():
    from common.agents.losses import pretrained_successor_loss

    omega = torch.tensor([[1.0, 2.0]])
    out = AgentOutput(
        torch.zeros(1, 4, requires_grad=True), torch.tensor([0.5]), torch.tensor([[1.0, 1.0]]), None, None, omega
    )
    next_phi, next_psi = torch.tensor([[0.5, 0.0]]), torch.tensor([[2.0, 1.0]])
    targets = LossTargets(
        actions=torch.tensor([0]),
        returns=torch.tensor([3.0]),
        sf_returns=torch.tensor([[0.0, 0.0]]),
        rewards=torch.tensor([0.0]),
        next_phi=next_phi,
        next_psi=next_psi,
        done=torch.tensor([False]),
        gamma=0.9,
    )
    # A_psi = ([0.5, 0] + 0.9 [2, 1] - [1, 1]) . [1, 2] = 1.3 - 0.2 = 1.1; log pi(a) = log 1/4
    ma = pretrained_successor_loss(out, targets, LossWeights(entropy=0.0, value=0.5, successor=0.1))
    torch.testing.assert_close(ma.policy, -torch.log(torch.tensor(0.25)) * 1.1)
    # hybrid: lambda A_psi + (R - V) = 0.5 * 1.1 + 2.5 ; value loss 0.5 * (3 - 0.5)^2
    weights = LossWeights(entropy=0.0, value=0.5, successor=0.1, hybrid_lambda=0.5)
    hybrid = pretrained_successor_loss(out, targets, weights, hybrid=True)
    torch.testing.assert_close(hybrid.policy, -torch.log(torch.tensor(0.25)) * (0.55 + 2.5))
    torch.testing.assert_close(hybrid.value, torch.tensor(0.5 * 2.5**2))


@pytest.mark.parametrize("agent", ["zhu", "usf", "sfdp", "vusfa"])
def test_a_precomputed_goal_code_gives_the_same_outputs(agent):
    """The evaluator encodes each goal once per batch; the outputs must not change."""
    net = build_network(agent, feature_dim=16, history=2, num_scenes=2).eval()
    state, goal, scene = torch.randn(5, 2, 16), torch.randn(5, 2, 16), torch.tensor([0, 1, 1, 0, 1])
    with torch.no_grad():
        direct = net(state, goal, scene)
        cached = net(state, None, scene, net.encode_goal(goal))
    for a, b in zip(direct, cached):
        if a is not None:
            torch.testing.assert_close(a, b, rtol=0, atol=0)


class LinearAgent(torch.nn.Module):
    """An agent that exists only in this test: one linear layer from state and goal to logits and value."""

    def __init__(self, feature_dim: int, history: int, num_scenes: int):
        super().__init__()
        self.head = torch.nn.Linear(2 * feature_dim * history, 5)

    def encode_goal(self, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (goal.flatten(1),)

    def forward(self, state, goal, scene, goal_code=None) -> AgentOutput:
        (flat_goal,) = goal_code or self.encode_goal(goal)
        out = self.head(torch.cat([state.flatten(1), flat_goal], dim=1))
        return AgentOutput(out[:, :4], out[:, 4])


def test_an_agent_is_one_row_and_its_network(monkeypatch, tiny_dir, tmp_path):
    """docs/agents.md: a new agent needs its network class and its row, nothing else. This one is trained
    in-process, checkpointed, and evaluated with the zero-shot protocol."""
    from common.evaluation.zero_shot import ZeroShotOptions, zero_shot
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.hogwild import HogwildTrainer

    monkeypatch.setitem(AGENTS, "linear", AgentSpec("linear", LinearAgent, a3c_loss))
    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    config = load_config(None, {"agent": "linear", "history": 1, "workers": 1, "envs_per_worker": 4, "frames": 400})
    summary = HogwildTrainer(config, scenes, [(0, g) for g in scenes[0].training_goals], tmp_path / "run").run()
    assert summary["agent"] == "linear" and summary["frames"] >= 400 and summary["updates"] > 0
    checkpoint = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert set(checkpoint["model"]) == {"head.weight", "head.bias"}
    evaluated, _ = zero_shot(tmp_path / "run" / "checkpoint.pt", scenes, tmp_path / "eval", ZeroShotOptions(2, 2, 20))
    assert evaluated["overall"]["all"]["episodes"] > 0


@pytest.mark.parametrize("agent", ["zhu", "sfdp", "vusfa"])
def test_bfloat16_gradients_point_where_float32_gradients_do(agent, tiny_dir):
    """The same rollout's update in both precisions: every tensor's gradient has the same direction within
    rounding (cosine > 0.99), and the same parameters take part."""
    from common.env.vector import VectorNavigationEnv
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.rollout import RolloutCollector, compute_update, input_table

    cpu = torch.device("cpu")
    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    tasks = [(0, g) for g in scenes[0].training_goals]
    configs = {p: load_config(None, {"agent": agent, "history": 1, "precision": p}) for p in ("fp32", "bf16")}
    torch.manual_seed(0)
    net = build_network(agent, scenes[0].feature_dim, 1, 1)
    env = VectorNavigationEnv(scenes, [tasks[k % len(tasks)] for k in range(16)], history=1)
    rollout = RolloutCollector(env, net, configs["fp32"], cpu, 0, lambda episode: None).collect()
    updates = {}
    for precision, config in configs.items():
        torch.manual_seed(1)  # vusfa samples its goal code: the same noise in both
        updates[precision] = compute_update(net, rollout, input_table(env.feature_table, precision, cpu), config)
    for (name, _), exact, rounded in zip(net.named_parameters(), updates["fp32"].grads, updates["bf16"].grads):
        assert (exact is None) == (rounded is None), name
        if exact is not None and exact.norm() > 1e-6:
            cosine = torch.nn.functional.cosine_similarity(exact.flatten(), rounded.flatten(), dim=0)
            assert cosine > 0.99, (name, float(cosine))
    assert updates["fp32"].losses.keys() == updates["bf16"].losses.keys()


def test_an_averaged_loss_is_the_summed_loss_per_frame(tiny_dir):
    """loss_reduction=mean divides the summed policy and value terms by the rollout's frames, and the
    gradient with them (zhu has no other term), before any clipping."""
    from common.env.vector import VectorNavigationEnv
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.rollout import RolloutCollector, compute_update, input_table

    cpu = torch.device("cpu")
    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    tasks = [(0, g) for g in scenes[0].training_goals]
    configs = {
        r: load_config(None, {"history": 1, "precision": "fp32", "grad_clip": 1e9, "loss_reduction": r})
        for r in ("sum", "mean")
    }
    torch.manual_seed(0)
    net = build_network("zhu", scenes[0].feature_dim, 1, 1)
    env = VectorNavigationEnv(scenes, [tasks[k % len(tasks)] for k in range(16)], history=1)
    rollout = RolloutCollector(env, net, configs["sum"], cpu, 0, lambda episode: None).collect()
    table = input_table(env.feature_table, "fp32", cpu)
    summed, averaged = (compute_update(net, rollout, table, configs[r]) for r in ("sum", "mean"))
    assert rollout.frames == 5 * 16
    assert averaged.losses["loss"] == pytest.approx(summed.losses["loss"] / rollout.frames, rel=1e-4)
    for total, mean in zip(summed.grads, averaged.grads):
        torch.testing.assert_close(mean, total / rollout.frames, rtol=1e-4, atol=1e-9)
    with pytest.raises(ValueError, match="loss_reduction must be one of sum, mean"):
        load_config(None, {"loss_reduction": "max"})


@pytest.mark.parametrize("agent", ["usf", "vusfa"])
@pytest.mark.parametrize("time_limit_terminal", [True, False])
def test_the_successor_targets_read_the_state_after_each_step(agent, time_limit_terminal, tiny_dir):
    """The outputs the SF returns and the time-limit bootstrap read, reused from the rollout's own forward pass
    where an episode went on, equal a forward pass over every next state, ended episodes' final states included."""
    from common.env.vector import VectorNavigationEnv
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.rollout import RolloutCollector, _after_each_step, _observations

    cpu = torch.device("cpu")
    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    tasks = [(0, g) for g in scenes[0].training_goals]
    config = load_config(None, {"agent": agent, "history": 2, "precision": "fp32", "t_max": 6})
    torch.manual_seed(0)
    net = build_network(agent, scenes[0].feature_dim, 2, 1).eval()  # vusfa: the goal mean, no sampled noise
    env = VectorNavigationEnv(
        scenes, [tasks[k % len(tasks)] for k in range(8)], history=2, max_episode_steps=3,
        time_limit_terminal=time_limit_terminal,
    )  # fmt: skip
    collector = RolloutCollector(env, net, config, cpu, 0, lambda episode: None)
    collector.collect()
    rollout = collector.collect()  # starts mid-episode, and episodes end within it
    assert (rollout.terminated | rollout.truncated).any() and not (rollout.terminated | rollout.truncated).all()
    table, steps = collector.table, rollout.actions.shape[0]
    scenes_per_step = torch.as_tensor(rollout.scene_index).repeat(steps)
    with torch.no_grad():
        goal_code = tuple(c.repeat(steps, 1) for c in net.encode_goal(_observations(rollout.goals, table, cpu)))
        out = net(_observations(rollout.states, table, cpu).flatten(0, 1), None, scenes_per_step, goal_code)
        boot = net(
            _observations(rollout.last_states, table, cpu), None, torch.as_tensor(rollout.scene_index),
            tuple(c[: rollout.goals.shape[0]] for c in goal_code),
        )  # fmt: skip
        reused = _after_each_step(net, rollout, out, boot, table, scenes_per_step, goal_code)
        direct = net(_observations(rollout.next_states, table, cpu).flatten(0, 1), None, scenes_per_step, goal_code)
    for name in ("value", "psi", "phi"):
        torch.testing.assert_close(getattr(reused, name), getattr(direct, name), rtol=1e-5, atol=1e-5, msg=name)


@pytest.mark.parametrize("vtrace", [False, True])
@pytest.mark.parametrize("agent", ["zhu", "usf"])
def test_a_truncated_episode_bootstraps_from_the_state_it_was_cut_in_and_a_terminal_does_not(agent, vtrace, tiny_dir):
    """Two envs take the same steps a -> b -> c with the same rewards; the second step ends env 0's episode at
    the time limit (truncated) and env 1's at a terminal, and both go on from a new start d. Env 0's returns
    include gamma V(c), and its successor-feature returns gamma psi(c); env 1's include neither, and neither
    reads d. Acting on-policy, V-trace's targets are the same n-step returns."""
    from common.env.vector import VectorNavigationEnv
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.rollout import Rollout, input_table, rollout_targets

    cpu = torch.device("cpu")
    scene = load_scene(sorted(tiny_dir.glob("*.h5"))[0])
    goal = int(scene.training_goals[0])
    a, b, c, d = [s for s in range(scene.num_states) if s != goal][:4]
    env = VectorNavigationEnv([scene], [(0, goal)], history=1)
    config = load_config(None, {"agent": agent, "history": 1, "precision": "fp32"})
    gamma = config.gamma
    torch.manual_seed(0)
    net = build_network(agent, scene.feature_dim, 1, 1)

    def outputs(ids: list[int]) -> AgentOutput:
        features = torch.as_tensor(env.features(np.array(ids)[:, None]))
        with torch.no_grad():
            return net(
                features,
                torch.as_tensor(env.features(np.full((len(ids), 1), goal))),
                torch.zeros(len(ids), dtype=torch.long),
            )

    def both(first, second) -> np.ndarray:  # (T=2, B=2, history 1): the same id in both envs at each step
        return np.array([[[first]] * 2, [[second]] * 2])

    rewards = np.array([[-0.01, -0.01], [0.5, 0.5]], dtype=np.float32)
    rollout = Rollout(
        states=both(a, b),
        next_states=both(b, c),
        last_states=np.array([[d], [d]]),
        goals=np.array([[goal], [goal]]),
        scene_index=np.zeros(2, dtype=np.int64),
        actions=np.array([[0, 0], [1, 1]]),
        rewards=rewards,
        terminated=np.array([[False, False], [False, True]]),
        truncated=np.array([[False, False], [True, False]]),
        behaviour_logits=outputs([a, a, b, b]).logits.view(2, 2, -1).numpy(),  # on-policy: V-trace is n-step
        version=0,
    )
    _, targets = rollout_targets(net, rollout, input_table(env.feature_table, "fp32", cpu), config, vtrace=vtrace)

    now, cut, restart = outputs([b]), outputs([c]), outputs([d])
    assert abs(float(cut.value - restart.value)) > 1e-4  # reading d instead of c would show
    r0, r1, value_c = float(rewards[0, 0]), float(rewards[1, 0]), float(cut.value)
    truncated_returns = [r0 + gamma * (r1 + gamma * value_c), r1 + gamma * value_c]
    terminal_returns = [r0 + gamma * r1, r1]
    returns = targets.returns.view(2, 2)
    torch.testing.assert_close(returns[:, 0], torch.tensor(truncated_returns), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(returns[:, 1], torch.tensor(terminal_returns), rtol=1e-5, atol=1e-6)
    # omega (usf-ma, usf-hybrid) regresses the rewards themselves, and only the terminal is done for A_psi
    torch.testing.assert_close(targets.rewards, torch.as_tensor(rewards).flatten())
    assert targets.done.view(2, 2).tolist() == [[False, False], [False, True]]
    if agent == "usf":
        phi_b, phi_c, psi_c = now.phi[0], cut.phi[0], cut.psi[0]
        sf = targets.sf_returns.view(2, 2, -1)
        torch.testing.assert_close(sf[1, 0], phi_c + gamma * psi_c, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(sf[0, 0], phi_b + gamma * (phi_c + gamma * psi_c), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(sf[1, 1], phi_c, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(sf[0, 1], phi_b + gamma * phi_c, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(targets.next_psi.view(2, 2, -1)[1, 0], psi_c, rtol=1e-5, atol=1e-6)


def test_threads_learn_together_on_one_shared_network(tiny_dir):
    """The learner's appliers all compute on the shared weights (no copy per step), in float32 too, where the
    layers keep the weights themselves for the backward pass: a thread's gradient is its own rollout's, never
    mixed with another thread's, and another thread's step during its backward pass is no error."""
    import itertools
    import threading

    from common.agents.optim import SharedRMSProp
    from common.env.vector import VectorNavigationEnv
    from common.scenes.format import load_scene
    from common.training.config import load_config
    from common.training.rollout import RolloutCollector, compute_update, input_table

    cpu = torch.device("cpu")
    scenes = [load_scene(p) for p in sorted(tiny_dir.glob("*.h5"))]
    tasks = [(0, g) for g in scenes[0].training_goals]
    config = load_config(None, {"history": 1, "precision": "fp32"})
    torch.manual_seed(0)
    net = build_network("zhu", scenes[0].feature_dim, 1, 1)
    env = VectorNavigationEnv(scenes, [tasks[k % len(tasks)] for k in range(64)], history=1)
    collector = RolloutCollector(env, net, config, cpu, 0, lambda episode: None)
    rollouts, table = [collector.collect() for _ in range(2)], input_table(env.feature_table, "fp32", cpu)
    alone = [compute_update(net, rollout, table, config).grads for rollout in rollouts]

    def in_threads(*works) -> list[BaseException]:
        """Each work in a thread of its own, until the first one is done."""
        errors: list[BaseException] = []
        done = threading.Event()

        def run(work, index: int) -> None:
            try:
                while not done.is_set():
                    work()
                    if index == 0 and next(counter) >= 10:
                        done.set()
            except BaseException as exc:
                errors.append(exc)
                done.set()

        counter = itertools.count(1)
        threads = [threading.Thread(target=run, args=(work, i)) for i, work in enumerate(works)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return errors

    def check(index: int):
        def work() -> None:
            for mine, expected in zip(compute_update(net, rollouts[index], table, config).grads, alone[index]):
                torch.testing.assert_close(mine, expected, rtol=1e-5, atol=1e-7)

        return work

    assert in_threads(check(0), check(1)) == []
    optimizer = SharedRMSProp(net.parameters())
    before = [p.detach().clone() for p in net.parameters()]
    # one thread learns while the other steps as fast as it can, so steps land inside its backward passes
    assert (
        in_threads(
            lambda: optimizer.step(compute_update(net, rollouts[0], table, config).grads, 1e-6),
            lambda: optimizer.step(alone[1], 1e-6),
        )
        == []
    )
    assert all(p.isfinite().all() for p in net.parameters())
    assert any(not torch.equal(p, b) for p, b in zip(net.parameters(), before))
