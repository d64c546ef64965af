"""The hand-written backward passes give autograd's gradients, for the MLPs and for the whole PPO loss
(``ppo.minibatch_loss``, the agent's own autograd path and readable reference)."""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch
from torch.distributions import Categorical

from rltrain_service.agents import backprop
from rltrain_service.agents.networks import mlp
from rltrain_service.agents.ppo import PPO, PPOHyperparameters, minibatch_loss, update_stats


@pytest.mark.parametrize("activation", ["tanh", "relu"])
@pytest.mark.parametrize("hidden", [[5], [7, 6], [8, 8, 8]])
def test_mlp_backward_matches_autograd(activation, hidden):
    torch.manual_seed(0)
    net = mlp(3, hidden, 2, activation, out_gain=1.0)
    x = torch.randn(11, 3)
    upstream = torch.randn(11, 2)

    (net(x) * upstream).sum().backward()
    expected = [p.grad.clone() for p in net.parameters()]
    for p in net.parameters():
        p.grad = None

    layers = backprop.linear_layers(net)
    with torch.no_grad():
        out, inputs = backprop.forward(layers, x, activation)
        torch.testing.assert_close(out, net(x))
        backprop.backward(layers, inputs, upstream, activation)
    for got, want in zip((p.grad for p in net.parameters()), expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape", [(1,), (11, 7), (4, 256, 32), (3, 5, 33)])
def test_relus_backward_kernel_equals_the_written_formula(shape):
    """``threshold_backward`` (the fast path) gives ``grad * (h > 0)`` (the readable reference) exactly,
    zeros included, where h is a ReLU's output (exact zeros among its values)."""
    torch.manual_seed(len(shape))
    grad, h = torch.randn(shape), torch.relu(torch.randn(shape))
    h.view(-1)[0] = 0.0
    got = backprop._activation_backward(grad, h, "relu")
    assert torch.equal(got, grad * (h > 0)) and bool((got[h == 0] == 0).all())


@pytest.mark.parametrize("shape", [(1,), (256, 64), (4, 256, 32), (3, 5, 33)])
def test_the_fast_tanh_is_torchs_tanh_to_float32_rounding(shape):
    """``tanh_`` (numpy's kernel, the fast path) against ``torch.tanh`` (the readable reference), within
    float32's epsilon relative to the value, over the range a layer's pre-activation takes, saturation
    and signed zeros included."""
    torch.manual_seed(len(shape))
    x = torch.randn(shape) * 4
    x.view(-1)[0] = -0.0
    want = torch.tanh(x)
    got = backprop.tanh_(x.clone())
    assert got.dtype == torch.float32 and got.shape == want.shape
    ulp = torch.finfo(torch.float32).eps * want.abs().clamp(min=torch.finfo(torch.float32).tiny)
    assert bool(((got - want).abs() <= ulp).all())
    assert torch.equal(torch.signbit(got), torch.signbit(want))
    assert bool((got.abs() <= 1).all())


def test_the_fast_tanh_works_in_place_and_leaves_other_tensors_to_torch():
    h = torch.randn(7, 5)
    assert backprop.tanh_(h) is h  # a layer's fresh output, overwritten
    others = (torch.randn(5, 7).t(), torch.randn(7, 5, dtype=torch.float64), torch.randn(3, requires_grad=True) * 1)
    for other in others:
        want = torch.tanh(other.detach())
        got = backprop.tanh_(other)
        torch.testing.assert_close(got.detach(), want, rtol=0, atol=0)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
@pytest.mark.parametrize("options", [
    {},
    {"ent_coef": 0.05, "activation": "relu"},
    {"clip_range_vf": 0.1, "normalize_advantage": False, "hidden_sizes": [16, 16, 16]},
])
def test_ppo_hand_written_gradients_equal_its_autograd_path(env_id, options):
    env = gym.make(env_id)
    agent = PPO(env.observation_space, env.action_space, PPOHyperparameters(**options), seed=0)
    model = agent.model
    n = 64
    torch.manual_seed(1)
    obs = torch.randn(n, env.observation_space.shape[0])
    with torch.no_grad():
        # Old log-probabilities near the current ones, so some ratios fall inside the clip range and some outside.
        actions, log_probs, values = model.sample(obs)
    old_log_probs = log_probs + 0.3 * torch.randn(n)
    old_values = values + 0.2 * torch.randn(n)
    advantages, returns = torch.randn(n), torch.randn(n)
    clip = 0.2
    batch = (obs, actions, old_log_probs, advantages, returns, old_values, clip)

    autograd_terms = agent._minibatch_gradients_autograd(*batch)  # minibatch_loss(...).backward()
    expected = [p.grad.clone() for p in agent.parameters]
    for p in agent.parameters:
        p.grad = None

    terms = agent._minibatch_gradients(*batch)
    for got, want in zip((p.grad for p in agent.parameters), expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    stats = update_stats([terms], clip)
    reference = update_stats([autograd_terms], clip)
    for name in ("pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac"):
        assert stats[name] == pytest.approx(reference[name], rel=1e-5, abs=1e-6), name
    loss, _ = minibatch_loss(agent.hp, model, *batch)
    assert float(loss.detach()) == pytest.approx(reference["pg_loss"] - agent.hp.ent_coef * reference["entropy"]
                                        + agent.hp.vf_coef * reference["v_loss"], rel=1e-5, abs=1e-6)
    with torch.no_grad():
        log_ratio = model.log_prob(model.distribution(obs), actions) - old_log_probs
    ratio = log_ratio.exp()
    assert 0.0 < stats["clip_frac"] < 1.0  # the test covers both branches of the clip
    assert stats["clip_frac"] == pytest.approx(float(((ratio - 1).abs() > clip).float().mean()))
    assert stats["approx_kl"] == pytest.approx(float(((ratio - 1) - log_ratio).mean()), rel=1e-5)


def test_update_stats_are_means_over_every_sample_of_every_minibatch():
    env = gym.make("CartPole-v1")
    agent = PPO(env.observation_space, env.action_space, PPOHyperparameters(), seed=0)
    torch.manual_seed(2)
    batches = []
    for n in (64, 37):  # a full minibatch and a short last one
        obs = torch.randn(n, 4)
        with torch.no_grad():
            actions, log_probs, values = agent.model.sample(obs)
        batches.append((obs, actions, log_probs + 0.3 * torch.randn(n), torch.randn(n), torch.randn(n), values, 0.2))
    terms = [agent._minibatch_gradients(*batch) for batch in batches]
    stats = update_stats(terms, 0.2)
    joined = [torch.cat(parts) for parts in zip(*(b[:6] for b in batches), strict=True)]
    with torch.no_grad():
        parts = reference_terms_per_sample(agent, *joined, sizes=[b[0].shape[0] for b in batches])
    for name, values in parts.items():
        assert stats[name] == pytest.approx(float(values.mean()), rel=1e-5, abs=1e-7), name


def reference_terms_per_sample(agent: PPO, obs, actions, old_log_probs, advantages, returns, old_values, sizes):
    """Per-sample loss terms (discrete actions), advantages normalised within each minibatch of ``sizes``."""
    model = agent.model
    dist = Categorical(logits=model.actor(obs))
    log_ratio = dist.log_prob(actions) - old_log_probs
    ratio = log_ratio.exp()
    normalised = torch.cat([(a - a.mean()) / (a.std() + 1e-8) for a in advantages.split(sizes)])
    clip = 0.2
    pg = torch.max(-normalised * ratio, -normalised * torch.clamp(ratio, 1 - clip, 1 + clip))
    return {"pg_loss": pg, "v_loss": (model.critic(obs).squeeze(-1) - returns) ** 2,
                  "entropy": dist.entropy(), "approx_kl": (ratio - 1) - log_ratio,
                  "clip_frac": ((ratio - 1).abs() > clip).float()}
