"""Packed seeds: several seeds of one PPO job spec trained in one process as one batched model.

At CartPole's size one seed leaves most of a core idle in every torch call: the per-call overhead, not
the arithmetic, sets the speed (see ``backprop``). Packed, S seeds share each call: every weight gets a
seed dimension first, the forward and backward passes are batched matrix products
(``backprop.forward_packed`` / ``backward_packed``), and one optimizer step updates every parameter of
every seed in a handful of operations on one flat ``(S, parameters)`` buffer.

Each seed keeps what makes it its own run, as if trained alone (``ppo.PPO.learn``, the readable
reference this follows step for step):

- its own environments, reset from its own seed, and its own ``TrainingContext`` (counters, evaluations,
  checkpoints, metrics, stop requests), so each seed is its own job with its own results;
- its own random streams: action sampling draws from a generator of its own, which starts where its
  solo run's global generator would be after the same initialisation, and minibatch shuffling from its
  own generator seeded as in the solo run;
- its own optimizer state (Adam's moments and step count), its own learning-rate and clip-range
  schedule (each seed's budget runs on its own step count) and its own gradient clipping;
- its own end: a seed leaves the pack when its run is done (solved, budget spent, stopped), and the
  others carry on without it (a seed of the group still queued may take its place: ``refill``); the
  last one left, with no seed to take the others' places, goes on along its solo path (``go_on_alone``).

Each seed's ``PPO`` agent stays the one its checkpoints, evaluations and ``predict`` go through: its
parameters and Adam moments are views of its row of the packed buffers, so a packed seed's checkpoint
is an ordinary PPO checkpoint (it resumes packed or alone), and the evaluation sees the packed weights.

Bit for bit: the network passes, the sampling, GAE and the minibatch order are the same numbers as the
solo run's, so a seed's first rollout is its solo rollout (``tests/test_packed.py`` checks it bit for
bit, on CartPole and on Pendulum). The update is not, for two reasons:

1. A seed's rollout holds its own number of real transitions (autoreset steps are left out), so the
   last minibatch of an epoch has a different size per seed. The packed update pads it to the longest
   with masked samples, and sums over a padded minibatch round differently from sums over the
   unpadded one.
2. Each seed's gradient is clipped by its norm taken over the packed row in one reduction, where the
   solo run takes the norm of the per-parameter norms; when clipping bites, the two round apart. (Adam
   itself is the solo run's fused kernel, called on the seed's rows: with the same gradient it gives
   the same numbers, ``tests/test_packed.py``.)

The difference after one update is at float32 rounding (the tests bound it). As in any RL run, such a
difference grows over training until a seed's trajectory parts from its solo one; the packed seeds
learn as well as solo ones (the tests train four to solved).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from rltrain_service.agents import backprop
from rltrain_service.agents.base import TrainingContext
from rltrain_service.agents.common import encode_observations
from rltrain_service.agents.onpolicy import Rollout, VectorCollector, bootstrap_truncated, compute_gae
from rltrain_service.agents.ppo import PPO, MinibatchTerms, approx_kl, loss_gradients, update_stats
from rltrain_service.envs.cartpole import FastCartPoleVectorEnv, settings, step_together
from rltrain_service.envs.catalog import make_vec_env

#: The agents whose seeds can be packed.
PACKABLE_AGENTS = ("ppo",)


def unpackable_reason(agent: str) -> str | None:
    """Why ``agent``'s seeds cannot be packed (the message of a 422 naming ``pack``), or None."""
    if agent in PACKABLE_AGENTS:
        return None
    return f"agent '{agent}' cannot be packed (packing takes {', '.join(PACKABLE_AGENTS)}); use pack 1"


class PackedActorCritic:
    """S ``ActorCritic`` models of one shape as one: every parameter (in ``model.parameters()`` order) is
    a column range of the flat ``(S, P)`` buffer ``flat``, and each seed's own model parameters are views
    of its row. Adam's moments (``exp_avg``, ``exp_avg_sq``) and step counts are packed the same way, as
    views into each seed's own ``torch.optim.Adam`` state."""

    def __init__(self, agents: list[PPO]):
        first = agents[0].model
        self.continuous, self.activation = first.continuous, first.activation
        self.observation_space = first.observation_space
        self.n_actions = 0 if first.continuous else int(cast(spaces.Discrete, first.action_space).n)
        self.shapes = [p.shape for p in first.parameters()]
        sizes = [p.numel() for p in first.parameters()]
        self.bounds = list(zip(np.cumsum([0, *sizes[:-1]]).tolist(), np.cumsum(sizes).tolist(), strict=True))
        index = {id(p): i for i, p in enumerate(first.parameters())}
        self.actor_index = [(index[id(w)], index[id(b)]) for w, b in first.actor_layers]
        self.critic_index = [(index[id(w)], index[id(b)]) for w, b in first.critic_layers]
        self.log_std_index = index[id(first.log_std)] if first.continuous else None
        #: Where each gradient ``_minibatch_gradients`` computes (actor layers, critic layers, log std)
        #: goes in the parameters' order.
        self.gradient_order = [i for pair in self.actor_index + self.critic_index for i in pair]
        if self.log_std_index is not None:
            self.gradient_order.append(self.log_std_index)
        assert sorted(self.gradient_order) == list(range(len(sizes)))
        self.agents = agents
        self.flat = torch.stack([torch.cat([p.detach().reshape(-1) for p in a.model.parameters()]) for a in agents])
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        self.steps = torch.zeros(len(agents))
        for s, agent in enumerate(agents):  # a resumed seed brings its Adam state
            states = [agent.optimizer.state.get(p) for p in agent.model.parameters()]
            if all(states):
                self.exp_avg[s] = torch.cat([st["exp_avg"].reshape(-1) for st in states])  # type: ignore[index]
                self.exp_avg_sq[s] = torch.cat([st["exp_avg_sq"].reshape(-1) for st in states])  # type: ignore[index]
                self.steps[s] = float(states[0]["step"])  # type: ignore[index]
        self._bind()

    def __len__(self) -> int:
        return len(self.agents)

    def _views(self, buffer: torch.Tensor) -> list[torch.Tensor]:
        n = buffer.shape[0]
        return [buffer[:, a:b].view(n, *shape) for (a, b), shape in zip(self.bounds, self.shapes, strict=True)]

    def _per_seed(self, buffer: torch.Tensor) -> list[list[torch.Tensor]]:
        """Each seed's row of a packed buffer, as views shaped as its parameters."""
        views = self._views(buffer)
        return [[view[s] for view in views] for s in range(buffer.shape[0])]

    def _bind(self) -> None:
        """Point every seed's model parameters and Adam state at its row of the packed buffers."""
        self.params = self._views(self.flat)
        #: Where ``_minibatch_gradients`` puts each minibatch's gradient (for ``adam_step``, which
        #: overwrites it): one buffer for the pack's life, not a fresh (S, P) tensor each step.
        self.gradients = torch.empty_like(self.flat)
        self._gradient_views = self._per_seed(self.gradients)
        #: Each seed's parameters and Adam moments, as views of its rows (what ``adam_step`` steps).
        self._seed_views = list(zip([[p[s] for p in self.params] for s in range(len(self.agents))],
                                    self._per_seed(self.exp_avg), self._per_seed(self.exp_avg_sq), strict=True))
        self.actor_layers = [(self.params[w], self.params[b]) for w, b in self.actor_index]
        self.critic_layers = [(self.params[w], self.params[b]) for w, b in self.critic_index]
        self.log_std = self.params[self.log_std_index] if self.log_std_index is not None else None
        for agent, step, (params, exp_avg, exp_avg_sq) in zip(self.agents, self.steps, self._seed_views, strict=True):
            for param, value, first, second in zip(agent.model.parameters(), params, exp_avg, exp_avg_sq, strict=True):
                param.data = value
                agent.optimizer.state[param] = {"step": step, "exp_avg": first, "exp_avg_sq": second}

    def add(self, agents: list[PPO]) -> None:
        """Take more seeds into the pack (a queued seed of the group, claimed as another finished), each
        with its own parameters and Adam state."""
        more = PackedActorCritic(agents)
        self.agents = [*self.agents, *agents]
        self.flat = torch.cat([self.flat, more.flat])
        self.exp_avg = torch.cat([self.exp_avg, more.exp_avg])
        self.exp_avg_sq = torch.cat([self.exp_avg_sq, more.exp_avg_sq])
        self.steps = torch.cat([self.steps, more.steps])
        self._bind()

    def keep(self, seeds: list[int]) -> None:
        """Drop every seed but ``seeds`` (positions in the pack). The dropped seeds' models keep their
        last values (views of the old buffers)."""
        rows = torch.tensor(seeds, dtype=torch.int64)
        self.agents = [self.agents[s] for s in seeds]
        self.flat, self.exp_avg, self.exp_avg_sq = (t.index_select(0, rows) for t in
                                                    (self.flat, self.exp_avg, self.exp_avg_sq))
        self.steps = self.steps.index_select(0, rows)
        self._bind()

    @torch.no_grad()
    def sample(self, obs: torch.Tensor, generators: list[torch.Generator],
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``ActorCritic.sample`` for every seed: obs ``(S, n, d)``; seed s draws from ``generators[s]``."""
        out, _ = backprop.forward_packed(self.actor_layers, obs, self.activation)
        if self.continuous:
            assert self.log_std is not None
            noise = torch.stack([torch.randn(out.shape[1:], generator=g) for g in generators])
            log_std = self.log_std.unsqueeze(1)
            actions = out + log_std.exp() * noise
            log_probs = (-0.5 * noise**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        else:
            log_all = torch.log_softmax(out, dim=-1)
            cdf = log_all.exp().cumsum(-1)
            below = torch.stack([torch.rand(out.shape[1], 1, generator=g) for g in generators]) > cdf
            actions = below.sum(-1).clamp_(max=out.shape[-1] - 1)
            log_probs = log_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        return actions, log_probs, self.value(obs)

    @torch.no_grad()
    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return backprop.forward_packed(self.critic_layers, obs, self.activation)[0].squeeze(-1)

    @torch.no_grad()
    def adam_step(self, grads: torch.Tensor, lr: torch.Tensor, active: torch.Tensor, max_grad_norm: float,
                  betas: tuple[float, float], eps: float) -> None:
        """Clip each seed's gradient to its global norm, then Adam for the seeds in ``active``: torch's
        fused kernel, the one each seed's solo run steps with (``common.clipped_adam_step``), called once
        per seed on its rows of the packed buffers (the kernel takes one learning rate per call). The
        other seeds' parameters, moments and step counts are left as they were. ``grads`` is the
        caller's own and is overwritten. ``lr``: each seed's learning rate, float64 (the solo run's is a
        Python float: rounded to float32 first, the kernel's step would differ).

        Nothing here makes an ``(S, P)`` tensor: written as expressions (``adam_reference``, the readable
        reference; ``tests/test_packed.py`` holds the two equal to float32 rounding), a step made a dozen,
        1.6 MB each for three 256x256 seeds, and glibc unmapped each one and faulted its pages in again
        for the next (6.7 million page faults and 34 s for 2,048 steps of three such seeds, against 4.7 s
        for one alone). The gradient itself comes in ``gradients``, a buffer of the pack's."""
        kernel = getattr(torch, "_fused_adam_", None)
        if kernel is None:  # a torch without the kernel
            self.adam_reference(grads, lr, active, max_grad_norm, betas, eps)
            return
        beta1, beta2 = betas
        norm = torch.linalg.vector_norm(grads, dim=1, keepdim=True)
        grads.mul_(torch.clamp(max_grad_norm / (norm + 1e-6), max=1.0))
        rates = lr.tolist()
        gradients = self._gradient_views if grads is self.gradients else self._per_seed(grads)
        for s in torch.nonzero(active).squeeze(1).tolist():
            params, exp_avg, exp_avg_sq = self._seed_views[s]
            step = self.steps[s]  # the seed's own optimizer state holds this view, once per parameter
            step.add_(1)
            # Parameter by parameter, as alone: the kernel rounds a tensor's last few elements (its
            # vector loop's remainder) differently from the rest.
            kernel(params, gradients[s], exp_avg, exp_avg_sq, [], [step] * len(params), amsgrad=False,
                   lr=rates[s], beta1=beta1, beta2=beta2, weight_decay=0.0, eps=eps, maximize=False)

    def adam_reference(self, grads: torch.Tensor, lr: torch.Tensor, active: torch.Tensor, max_grad_norm: float,
                       betas: tuple[float, float], eps: float) -> None:
        """``adam_step`` written as expressions (torch's Adam rule over the packed buffers): the readable
        reference, and the path of a torch without the fused kernel."""
        beta1, beta2 = betas
        norm = torch.linalg.vector_norm(grads, dim=1, keepdim=True)
        grads = grads * torch.clamp(max_grad_norm / (norm + 1e-6), max=1.0)
        steps = self.steps + active
        exp_avg = torch.lerp(self.exp_avg, grads, 1 - beta1)
        exp_avg_sq = self.exp_avg_sq * beta2 + (1 - beta2) * grads * grads
        bias1 = (1 - beta1 ** steps).unsqueeze(1)
        bias2 = (1 - beta2 ** steps).unsqueeze(1)
        denom = exp_avg_sq.sqrt() / bias2.sqrt() + eps
        updated = self.flat - (lr.unsqueeze(1) / bias1) * exp_avg / denom
        keep = active.unsqueeze(1)
        self.flat.copy_(torch.where(keep, updated, self.flat))
        self.exp_avg.copy_(torch.where(keep, exp_avg, self.exp_avg))
        self.exp_avg_sq.copy_(torch.where(keep, exp_avg_sq, self.exp_avg_sq))
        self.steps.copy_(steps)


def collect_packed(model: PackedActorCritic, lanes: list[VectorCollector], generators: list[torch.Generator],
                   n_steps: int, gamma: float, gae_lambda: float) -> Rollout:
    """``VectorCollector.collect`` for every seed at once: one packed forward pass per step, then each
    seed's own environments step with its actions. The ``Rollout``'s tensors have the seed dimension
    first, ``(S, steps * envs, ...)``, each seed's rows in its solo order."""
    S, n = len(lanes), lanes[0].n
    obs_dim = lanes[0].obs.shape[1]
    observations = np.zeros((n_steps, S, n, obs_dim), dtype=np.float32)
    action_shape = (n_steps, S, n, *(cast(spaces.Box, lanes[0].model.action_space).shape if model.continuous else ()))
    actions = torch.zeros(action_shape, dtype=torch.float32 if model.continuous else torch.int64)
    log_probs = torch.zeros((n_steps, S, n))
    values = np.zeros((n_steps, S, n), dtype=np.float32)
    rewards = np.zeros((n_steps, S, n), dtype=np.float32)
    ends = np.zeros((n_steps, S, n), dtype=bool)
    valid = np.zeros((n_steps, S, n), dtype=np.float32)
    for t in range(n_steps):
        for s, lane in enumerate(lanes):
            observations[t, s] = lane.obs
        action, log_probs[t], value = model.sample(torch.from_numpy(observations[t]), generators)
        values[t] = value.numpy()
        actions[t] = action
        steps = _step_lanes(lanes, action)
        if any(truncated.any() for _, _, truncated, _ in steps):
            final = np.stack([lane.final_obs for lane in lanes])
            final_values = model.value(torch.from_numpy(final)).numpy()
        for s, (r, terminated, truncated, ok) in enumerate(steps):
            if truncated.any():
                r = bootstrap_truncated(r, truncated, terminated, final_values[s], gamma)
            rewards[t, s], ends[t, s], valid[t, s] = r, terminated | truncated, ok
    last_values = model.value(torch.from_numpy(np.stack([lane.obs for lane in lanes]))).numpy()
    # GAE runs down each column on its own: every seed's envs side by side are its solo arithmetic.
    columns = (n_steps, S * n)
    advantages, returns = compute_gae(rewards.reshape(columns), values.reshape(columns),
                                      (ends | (valid == 0)).reshape(columns), last_values.reshape(S * n),
                                      gamma, gae_lambda)

    def per_seed(x: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(steps, S, envs, ...) -> (S, steps * envs, ...), each seed's rows in its solo (step, env) order."""
        tensor = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
        tensor = tensor.reshape(n_steps, S, n, *tensor.shape[3:]) if tensor.dim() == 2 else tensor
        return tensor.transpose(0, 1).reshape(S, n_steps * n, *tensor.shape[3:])

    return Rollout(per_seed(observations), per_seed(actions), per_seed(log_probs),
                         per_seed(advantages), per_seed(returns), per_seed(values), per_seed(valid))


def _step_lanes(lanes: list[VectorCollector], action: torch.Tensor,
                ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Each lane's ``_step`` with its seed's actions (``action``: (S, envs, ...)). CartPole lanes step their
    envs together (``envs.cartpole.step_together``: one step's numpy calls for every seed, where each
    seed's own step cost them once per seed), and each lane then records its part; the same numbers as
    stepping each alone (``tests/test_packed.py``, ``tests/test_cartpole.py``)."""
    if len(lanes) > 1 and all(type(lane.envs) is FastCartPoleVectorEnv for lane in lanes):
        envs = [cast(FastCartPoleVectorEnv, lane.envs) for lane in lanes]
        stepped = step_together(envs, np.concatenate([lane.model.env_actions(action[s])
                                                      for s, lane in enumerate(lanes)]))
        if stepped is not None:
            results, start = [], 0
            for lane in lanes:
                mine = slice(start, start + lane.n)
                results.append(lane._stepped(*(x[mine] for x in stepped)))
                start += lane.n
            return results
    return [lane._step(action[s]) for s, lane in enumerate(lanes)]


def update_packed(model: PackedActorCritic, hp: Any, rollout: Rollout, clip: torch.Tensor, lr: torch.Tensor,
                  updating: torch.Tensor, shuffles: list[torch.Generator]) -> list[dict[str, float] | None]:
    """``PPO._update`` for every seed in ``updating`` (a bool per seed): the same epochs, minibatches and
    early stop, per seed; returns each updated seed's statistics (None for the others)."""
    S, B = len(model), hp.batch_size
    samples = rollout.valid.shape[1]
    seeds = torch.arange(S).unsqueeze(1)
    indexes = [torch.nonzero(rollout.valid[s]).squeeze(1) for s in range(S)]
    per_sample = torch.stack([rollout.log_probs, rollout.advantages, rollout.returns, rollout.values])
    one_hot = None
    if not model.continuous:
        one_hot = torch.zeros(*rollout.actions.shape, model.n_actions)
        one_hot.scatter_(-1, rollout.actions.unsqueeze(-1), 1.0)
    running = updating.clone()  # seeds whose epochs go on (target_kl stops each on its own)
    # Each epoch's minibatch terms go into buffers of their own, allocated once per epoch: kept as one
    # small tensor per minibatch, they sat between the large freed gradient buffers, and glibc could
    # neither reuse nor return that memory (tests/test_packed.py, the heap test).
    kept: list[tuple[MinibatchTerms, torch.Tensor]] = []  # each epoch's terms, and whose they are
    batches = max(-(-index.numel() // B) for index in indexes)
    width = batches * B
    for _ in range(hp.n_epochs):
        if not bool(running.any()):
            break
        # A seed whose epochs have ended draws no permutation, as alone it would not.
        orders = [index[torch.randperm(index.numel(), generator=g)] if bool(going) else index
                  for index, g, going in zip(indexes, shuffles, running, strict=True)]
        # Padding repeats a seed's first sample (masked out): real numbers, so 0 * padding stays 0.
        padded = torch.stack([torch.cat([o, o[:1].expand(width - o.numel())]) if o.numel() else
                              o.new_zeros(width) for o in orders])
        # The samples that count: a seed's own (not padding), while its epochs go on.
        whose = torch.stack([torch.arange(width) < o.numel() for o in orders]) & running.unsqueeze(1)
        epoch: MinibatchTerms | None = None
        for k in range(batches):
            mb, mask = padded[:, k * B:(k + 1) * B], whose[:, k * B:(k + 1) * B].float()
            active = mask.any(1)
            if not bool(active.any()):
                continue
            rows = (seeds * samples + mb).reshape(-1)  # each seed's minibatch, as rows of (S * samples)
            old_log_probs, advantages, returns, old_values = _gathered(per_sample, rows, 1).unbind(0)
            obs = _gathered(rollout.observations, rows)
            actions = _gathered(rollout.actions, rows)
            terms, grads = _minibatch_gradients(model, hp, obs, actions, old_log_probs, advantages, returns,
                                                old_values, clip, None if one_hot is None else _gathered(one_hot, rows),
                                                mask)
            model.adam_step(grads, lr, active, hp.max_grad_norm, (0.9, 0.999), 1e-5)
            epoch = _terms_buffers(terms, width) if epoch is None else epoch
            _write_terms(epoch, terms, k * B)
        if epoch is None:
            continue
        kept.append((epoch, whose))
        if hp.target_kl is not None:
            for s in torch.nonzero(running).squeeze(1).tolist():
                if bool(whose[s].any()) and float(approx_kl([_select(epoch, whose[s], s)])) > hp.target_kl:
                    running[s] = False
    stats: list[dict[str, float] | None] = [None] * S
    if kept:
        joined, whose = _joined(kept)
        for s in torch.nonzero(updating).squeeze(1).tolist():
            stats[s] = update_stats([_select(joined, whose[s], s)] if bool(whose[s].any()) else [], float(clip[s]))
    return stats


def _gathered(x: torch.Tensor, rows: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """``x[seeds, mb]`` (with the seed dimension at ``dim``, samples after it): each seed's samples ``mb``,
    from ``rows = seeds * samples + mb`` flattened. One ``index_select`` of the seed and sample
    dimensions taken as one, where advanced indexing by two index tensors costs about twice as much
    (docs/benchmarks.md, twenty-sixth session); the same elements, so the same numbers."""
    shape = x.shape
    flat = x.reshape(*shape[:dim], shape[dim] * shape[dim + 1], *shape[dim + 2:])
    return flat.index_select(dim, rows).reshape(*shape[:dim], shape[dim], -1, *shape[dim + 2:])


def _term_tensors(terms: MinibatchTerms) -> list[torch.Tensor]:
    """Every tensor of ``terms``, a categorical's (p, log p) as two."""
    entropy = list(terms.entropy) if isinstance(terms.entropy, tuple) else [terms.entropy]
    return [terms.unclipped, terms.clipped, terms.value_error, terms.ratio, terms.log_ratio, *entropy]


def _terms_buffers(like: MinibatchTerms, width: int) -> MinibatchTerms:
    """Zeroed packed terms of ``width`` samples per seed, shaped as the minibatch terms ``like``."""
    def buffer(t: torch.Tensor) -> torch.Tensor:
        return t.new_zeros(t.shape[0], width, *t.shape[2:])

    entropy = like.entropy
    held = (buffer(entropy[0]), buffer(entropy[1])) if isinstance(entropy, tuple) else buffer(entropy)
    return MinibatchTerms(buffer(like.unclipped), buffer(like.clipped), buffer(like.value_error),
                          buffer(like.ratio), buffer(like.log_ratio), held)


def _write_terms(into: MinibatchTerms, terms: MinibatchTerms, start: int) -> None:
    """Copy a minibatch's terms into samples ``start`` onward of each seed's row of ``into``."""
    for buffer, part in zip(_term_tensors(into), _term_tensors(terms), strict=True):
        buffer[:, start:start + part.shape[1]] = part


def _joined(minibatches: list[tuple[MinibatchTerms, torch.Tensor]]) -> tuple[MinibatchTerms, torch.Tensor]:
    """Packed terms side by side along the sample dimension, and whose samples they are."""
    terms = [t for t, _ in minibatches]
    entropy: torch.Tensor | tuple[torch.Tensor, torch.Tensor]
    if isinstance(terms[0].entropy, tuple):
        parts = [cast(tuple[torch.Tensor, torch.Tensor], t.entropy) for t in terms]
        entropy = (torch.cat([p for p, _ in parts], dim=1), torch.cat([q for _, q in parts], dim=1))
    else:
        entropy = torch.cat([cast(torch.Tensor, t.entropy) for t in terms], dim=1)
    def cat(name: str) -> torch.Tensor:
        return torch.cat([getattr(t, name) for t in terms], dim=1)

    joined = MinibatchTerms(cat("unclipped"), cat("clipped"), cat("value_error"), cat("ratio"), cat("log_ratio"),
                            entropy)
    return joined, torch.cat([mask for _, mask in minibatches], dim=1)


def _select(terms: MinibatchTerms, mask: torch.Tensor, s: int) -> MinibatchTerms:
    """Seed ``s``'s own samples of packed terms."""
    entropy = terms.entropy
    if isinstance(entropy, tuple):
        entropy = (entropy[0][s][mask], entropy[1][s][mask])
    else:
        entropy = entropy[s][mask]
    return MinibatchTerms(terms.unclipped[s][mask], terms.clipped[s][mask], terms.value_error[s][mask],
                          terms.ratio[s][mask], terms.log_ratio[s][mask], entropy)


@torch.no_grad()
def _minibatch_gradients(model: PackedActorCritic, hp: Any, obs, actions, old_log_probs, advantages, returns,
                         old_values, clip: torch.Tensor, one_hot: torch.Tensor | None,
                         mask: torch.Tensor) -> tuple[MinibatchTerms, torch.Tensor]:
    """``PPO._minibatch_gradients`` for every seed: the terms, and the gradient as one ``(S, P)`` tensor
    in the parameters' order."""
    out, actor_inputs = backprop.forward_packed(model.actor_layers, obs, model.activation, exact=False)
    values, critic_inputs = backprop.forward_packed(model.critic_layers, obs, model.activation, exact=False)
    log_std = model.log_std.unsqueeze(1) if model.log_std is not None else None
    grads = loss_gradients(hp, model.continuous, out, values.squeeze(-1), actions, old_log_probs, advantages,
                           returns, old_values, clip, log_std, one_hot, mask)
    parts = backprop.backward_packed(model.actor_layers, actor_inputs, grads.out, model.activation)
    parts += backprop.backward_packed(model.critic_layers, critic_inputs, grads.values.unsqueeze(-1), model.activation)
    if grads.log_std is not None:
        parts.append(grads.log_std)
    S = len(model)
    ordered: list[torch.Tensor] = [parts[0]] * len(parts)
    for position, part in zip(model.gradient_order, parts, strict=True):
        ordered[position] = part.reshape(S, -1)
    return grads.terms, torch.cat(ordered, dim=1, out=model.gradients)


def take_global_generator(agent: PPO) -> None:
    """Give a packed seed's agent a generator of its own that starts where torch's global one is now:
    called right after its run is set up (seeded, or restored from a checkpoint), so its sampling draws
    the numbers its solo run would, and its checkpoints record that generator."""
    generator = torch.Generator()
    generator.set_state(torch.get_rng_state())
    agent.torch_generator = generator


@dataclass
class _Lane:
    """One seed in the pack: its position among the seeds, its environments and its random streams."""

    position: int
    collector: VectorCollector
    agent: PPO
    sampling: torch.Generator
    shuffling: torch.Generator
    evaluation: Evaluation


@dataclass(frozen=True)
class Evaluation:
    """Where a seed's evaluations run: its evaluation envs, reset from ``seed`` each time."""

    envs: gym.vector.VectorEnv
    seed: int


@torch.no_grad()
def evaluate_packed(model: PackedActorCritic, rows: list[int], evaluations: list[Evaluation],
                    ) -> list[tuple[float, float, float]]:
    """``common.evaluate_policy`` of the greedy policy of each seed in ``rows`` (positions in the pack),
    all at once: one packed forward pass per step, and the seeds' envs stepped together where they can be
    (``merged_cartpole``), else each seed's own envs with its actions (and no longer once its episodes
    have all ended). The same numbers as evaluating each alone."""
    index = torch.tensor(rows, dtype=torch.int64)
    layers = [(w.index_select(0, index), b.index_select(0, index)) for w, b in model.actor_layers]
    space = model.observation_space
    obs = [e.envs.reset(seed=e.seed)[0] for e in evaluations]
    n = evaluations[0].envs.num_envs
    merged = merged_cartpole([e.envs for e in evaluations])
    returns = np.zeros((len(rows), n))
    lengths = np.zeros((len(rows), n), dtype=np.int64)
    running = np.ones((len(rows), n), dtype=bool)
    x = torch.from_numpy(np.stack([encode_observations(space, o) for o in obs]))
    try:
        while running.any():
            out, _ = backprop.forward_packed(layers, x, model.activation)
            if merged is not None:
                actions = out.argmax(dim=2).reshape(-1).numpy()
                all_obs, rewards, terminated, truncated, _ = merged.step(actions)
                # Every seed's observations at once: (seeds * n, d) is (seeds, n, d), row for row.
                x = torch.from_numpy(encode_observations(space, all_obs).reshape(len(rows), n, -1))
                ended = (np.asarray(terminated) | np.asarray(truncated)).reshape(len(rows), n)
                returns += np.asarray(rewards, dtype=np.float64).reshape(len(rows), n) * running
                lengths += running
                running &= ~ended
                continue
            for k, evaluation in enumerate(evaluations):
                if not running[k].any():
                    continue
                agent_model = model.agents[rows[k]].model
                step_actions = (torch.clamp(out[k], agent_model.low, agent_model.high) if model.continuous
                                else out[k].argmax(dim=1)).numpy()
                obs[k], rewards, terminated, truncated, _ = evaluation.envs.step(step_actions)
                returns[k] += np.asarray(rewards, dtype=np.float64) * running[k]
                lengths[k] += running[k]
                running[k] &= ~(np.asarray(terminated) | np.asarray(truncated))
            x = torch.from_numpy(np.stack([encode_observations(space, o) for o in obs]))
    finally:
        if merged is not None:
            merged.close()
    return [(float(r.mean()), float(r.std()), float(length.mean())) for r, length in zip(returns, lengths,
                                                                                        strict=True)]


def merged_cartpole(vector_envs: list[gym.vector.VectorEnv]) -> gym.vector.VectorEnv | None:
    """The seeds' evaluation envs, just reset, as one CartPole vector env (``FastCartPoleVectorEnv``)
    holding all their states: one step of its elementwise physics moves every seed's envs, where stepping
    each seed's own costs its Python and numpy overhead once per seed (most of a packed evaluation's
    time, docs/benchmarks.md). Each env starts where its own seed's reset put it, so each episode is the one it
    would be alone; an evaluation counts each env's first episode only, so the merged env's autoresets
    (from its own random stream) never count. None unless every one is an unwrapped CartPole vector env
    with the same settings; the seeds' envs then step one by one. ``tests/test_packed.py`` holds packed
    evaluations equal to solo ones bit for bit."""
    from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv

    if len(vector_envs) < 2 or any(type(e) not in (CartPoleVectorEnv, FastCartPoleVectorEnv) for e in vector_envs):
        return None
    first = cast(CartPoleVectorEnv, vector_envs[0])
    if any(settings(e) != settings(first) for e in vector_envs):
        return None
    merged = FastCartPoleVectorEnv(num_envs=sum(e.num_envs for e in vector_envs),
                                   max_episode_steps=first.max_episode_steps,
                                   sutton_barto_reward=first._sutton_barto_reward)
    if settings(merged) != settings(first):
        merged.close()
        return None
    merged.reset()
    merged.state = np.concatenate([cast(CartPoleVectorEnv, e).state for e in vector_envs], axis=1)  # type: ignore[assignment]
    return merged


#: What ``refill`` hands ``learn_packed``: more seeds, set up, to train with the others.
Refill = Callable[[int], list[tuple[PPO, TrainingContext, Evaluation]]]


def learn_packed(agents: list[PPO], contexts: list[TrainingContext], evaluations: list[Evaluation],
                 on_done: Callable[[int], None], refill: Refill | None = None) -> None:
    """Train every seed until its context is done, as ``PPO.learn`` would alone; call ``on_done(i)`` (i:
    the seed's position in ``agents``, then in the order ``refill`` gave more) as each one finishes,
    while the others go on. ``refill(n)``, asked when n seeds have left the pack, may give up to n more
    (the group's queued seeds), so the pack stays full while its group has work.

    Periodic evaluations that fall due during a rollout run after it, every such seed's together
    (``evaluate_packed``), before the update: the policy has not changed meanwhile, so each gives the
    numbers it would have given at its timestep, where its metric is recorded. (Its ``best``
    checkpoint holds the counters of the end of that rollout, with the same weights.) The seeds that end
    unsolved in the same round get their last evaluation together too (``_run_final_evaluations``)."""
    hp = agents[0].hp
    positions = itertools.count()  # each seed's position: the order it was given in

    def lane(agent: PPO, ctx: TrainingContext, evaluation: Evaluation) -> _Lane | None:
        if agent.hp != hp:
            raise ValueError("packed seeds must share their hyperparameters")
        position = next(positions)
        if ctx.done:
            on_done(position)
            return None
        if agent.torch_generator is None:
            raise ValueError("a packed seed needs its own torch generator (take_global_generator)")
        ctx.defer_evaluations = True
        envs = make_vec_env(ctx.config.env, ctx.config.env_kwargs, hp.n_envs)
        return _Lane(position, VectorCollector(envs, agent.model, ctx, ctx.env_seed(agent.seed)), agent,
                     agent.torch_generator, torch.Generator().manual_seed(agent.seed), evaluation)

    lanes = [made for made in (lane(*given) for given in zip(agents, contexts, evaluations, strict=True)) if made]
    model = PackedActorCritic([lane.agent for lane in lanes]) if lanes else None
    try:
        while lanes:
            assert model is not None
            ctxs = [lane.collector.ctx for lane in lanes]
            if len(lanes) == 1:  # nothing left to pack it with: its own path is faster than a pack of one
                alone = lanes[0]
                go_on_alone(alone.agent, alone.collector, alone.sampling, alone.shuffling)  # to its end
            else:
                _packed_round(model, lanes, ctxs)
            stay = [k for k, ctx in enumerate(ctxs) if not ctx.done]
            leaving = [k for k, ctx in enumerate(ctxs) if ctx.done]
            if not leaving:
                continue
            _run_final_evaluations(model, lanes, ctxs, leaving)
            for k in leaving:
                lanes[k].collector.envs.close()
                ctxs[k].defer_evaluations = False  # a final evaluation not run with the others' runs at once
                on_done(lanes[k].position)
            lanes = [lanes[k] for k in stay]
            if stay:
                model.keep(stay)
            more = refill(len(leaving)) if refill else []
            joining = [made for made in (lane(*given) for given in more) if made]
            if joining:
                if lanes:
                    model.add([j.agent for j in joining])
                else:
                    model = PackedActorCritic([j.agent for j in joining])
                lanes += joining
    finally:
        for current in lanes:
            current.collector.envs.close()


def _packed_round(model: PackedActorCritic, lanes: list[_Lane], ctxs: list[TrainingContext]) -> None:
    """One rollout of every seed in the pack, its due evaluations, and the update of each seed not stopped."""
    hp = lanes[0].agent.hp
    remaining = [1.0 - ctx.budget_used for ctx in ctxs]
    lr = [hp.learning_rate * (r if hp.anneal_lr else 1.0) for r in remaining]
    clip = [hp.clip_range * (r if hp.anneal_clip_range else 1.0) for r in remaining]
    for current, rate in zip(lanes, lr, strict=True):
        current.agent.set_learning_rate(rate)  # what the seed's checkpoints record
    rollout = collect_packed(model, [lane.collector for lane in lanes], [lane.sampling for lane in lanes],
                             hp.n_steps, hp.gamma, hp.gae_lambda)
    _run_pending_evaluations(model, lanes, ctxs)
    updating = torch.tensor([not ctx.stopping for ctx in ctxs])
    if bool(updating.any()):
        rates = torch.tensor(lr, dtype=torch.float64)  # as alone, not rounded to float32 first
        stats = update_packed(model, hp, rollout, torch.tensor(clip).unsqueeze(1), rates,
                              updating, [lane.shuffling for lane in lanes])
        for ctx, rate, clip_s, values in zip(ctxs, lr, clip, stats, strict=True):
            if values is not None:
                ctx.log_train(learning_rate=rate, clip_range=clip_s, **values)


def go_on_alone(agent: PPO, collector: VectorCollector, sampling: torch.Generator,
                shuffling: torch.Generator) -> None:
    """Train a pack's last seed to its end on ``PPO.learn``'s own path (``PPO.train_from``), from where the
    pack left it: its environments (``collector``), its shuffling generator, and its sampling stream, which
    goes on in torch's global generator as alone (and so in its checkpoints). A pack of one seed cost
    1.2x its solo run (docs/benchmarks.md, twenty-fourth session). Its parameters and Adam state,
    views of the pack's buffers until now, become tensors of their own again, as alone: trained on
    parameters that are views part-way into one buffer, a solo run's weights differed from its own in
    the last bit after one update (the value head's one-output product takes a matrix-vector kernel that
    rounds by where the weight starts in memory: seen on batches of 1 and 33 rows), and the step count is
    one tensor the pack shares between a seed's parameters. So a pack of one that has not stepped yet trains as
    ``run_training`` does, bit for bit (``tests/test_packed.py``)."""
    ctx = collector.ctx
    for param in agent.model.parameters():
        param.data = param.data.clone()
        state = agent.optimizer.state.get(param)
        if state:
            agent.optimizer.state[param] = {name: value.clone() for name, value in state.items()}
    torch.set_rng_state(sampling.get_state())
    agent.torch_generator = None
    ctx.defer_evaluations = False
    agent.train_from(ctx, collector, shuffling)


def _evaluate_together(model: PackedActorCritic, lanes: list[_Lane], rows: list[int],
                       ) -> tuple[list[tuple[float, float, float]], float]:
    """``evaluate_packed`` of the seeds at ``rows``, and each one's share of its seconds."""
    started = time.perf_counter()
    outcomes = evaluate_packed(model, rows, [lanes[k].evaluation for k in rows])
    return outcomes, (time.perf_counter() - started) / len(rows)


def _run_pending_evaluations(model: PackedActorCritic, lanes: list[_Lane], ctxs: list[TrainingContext]) -> None:
    due = [k for k, ctx in enumerate(ctxs) if ctx.pending_evaluation is not None]
    if not due:
        return
    outcomes, duration = _evaluate_together(model, lanes, due)
    for k, (mean, std, length) in zip(due, outcomes, strict=True):
        ctx = ctxs[k]
        assert ctx.pending_evaluation is not None
        timestep, episode = ctx.pending_evaluation
        ctx.pending_evaluation = None
        ctx.record_evaluation(mean, std, length, duration, timestep, episode)


def _run_final_evaluations(model: PackedActorCritic, lanes: list[_Lane], ctxs: list[TrainingContext],
                           leaving: list[int]) -> None:
    """The last evaluation of the seeds at ``leaving`` that end now unsolved (``final_evaluation_due``:
    their budget spent), all in one packed evaluation, where each one's ``finish`` would run its own on the
    solo path one after another: the same numbers (a packed evaluation is each seed's solo one, bit for
    bit), recorded as each one's evaluation at its end, which ``finish`` then does not run again. A
    seed leaving alone keeps its own."""
    due = [k for k in leaving if ctxs[k].final_evaluation_due]
    if len(due) < 2:
        return
    outcomes, duration = _evaluate_together(model, lanes, due)
    for k, (mean, std, length) in zip(due, outcomes, strict=True):
        ctxs[k].record_evaluation_now(mean, std, length, duration)
