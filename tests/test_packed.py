"""Packed seeds (agents/packed.py) against the same seeds trained alone, and through the service."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from rltrain import Client, ValidationFailed
from rltrain_service.agents import backprop
from rltrain_service.agents.base import NullHooks
from rltrain_service.agents.common import clipped_adam_step
from rltrain_service.agents.networks import mlp
from rltrain_service.agents.onpolicy import Rollout, VectorCollector
from rltrain_service.agents.packed import (
    Evaluation,
    PackedActorCritic,
    _gathered,
    collect_packed,
    evaluate_packed,
    merged_cartpole,
    take_global_generator,
    update_packed,
)
from rltrain_service.agents.registry import AGENTS
from rltrain_service.agents.trainer import EVAL_SEED_OFFSET, TrainingRun, run_packed_training, run_training
from rltrain_service.envs.cartpole import step_together
from rltrain_service.envs.catalog import env_spaces, make_vec_env
from rltrain_service.jobs.resolve import resolve_hyperparameters
from rltrain_service.spec import CheckpointConfig, EvalConfig, JobSpec
from tests.factories import wait_until
from tests.serving import OPERATOR_KEY, module_server, start_server


def spec(seed: int, env: str = "CartPole-v1", **fields) -> JobSpec:
    hp = resolve_hyperparameters(AGENTS["ppo"], env, fields.pop("hyperparameters", {}), env_spaces(env)[0])
    base = {"total_timesteps": 5000, "eval": EvalConfig(every_timesteps=None, episodes=2),
            "checkpoint": CheckpointConfig(every_seconds=None)}
    return JobSpec(agent="ppo", env=env, hyperparameters=hp.model_dump(mode="json"), seed=seed, **{**base, **fields})


class Recorder(NullHooks):
    def __init__(self):
        self.metrics: list[tuple[str, int, dict]] = []
        self.checkpoints: list[tuple[str, dict, dict]] = []

    def metric(self, kind, timestep, episode, values):
        self.metrics.append((kind, timestep, values))

    def checkpoint(self, kind, timestep, episode, eval_return, tensors, metadata):
        self.checkpoints.append((kind, {k: np.array(v, copy=True) for k, v in tensors.items()}, metadata))

    def returns(self) -> list[float]:
        return [v["return"] for kind, _, v in self.metrics if kind == "episode"]


def solo_runs(specs: list[JobSpec]) -> list[TrainingRun]:
    """Each seed set up as its solo run would be, its sampling on a generator of its own (as packed)."""
    runs = []
    for s in specs:
        run = TrainingRun(s, NullHooks())
        take_global_generator(run.agent)
        runs.append(run)
    return runs


def test_packed_network_passes_equal_solo_bit_for_bit():
    torch.manual_seed(0)
    nets = [mlp(4, [16, 16], 3, "tanh", out_gain=0.01) for _ in range(3)]
    solo = [backprop.linear_layers(net) for net in nets]
    packed = [(torch.stack([layers[k][0] for layers in solo]), torch.stack([layers[k][1] for layers in solo]))
              for k in range(3)]
    x, upstream = torch.randn(3, 40, 4), torch.randn(3, 40, 3)
    with torch.no_grad():
        out, inputs = backprop.forward_packed(packed, x, "tanh")
        grads = backprop.backward_packed(packed, inputs, upstream, "tanh")
        for s, layers in enumerate(solo):
            alone, alone_inputs = backprop.forward(layers, x[s], "tanh")
            backprop.backward(layers, alone_inputs, upstream[s], "tanh")
            assert torch.equal(alone, out[s])
            for param, grad in zip((p for pair in layers for p in pair), grads, strict=True):
                assert torch.equal(param.grad, grad[s])


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])
def test_first_rollout_is_the_solo_rollout_bit_for_bit(env, monkeypatch):
    """Three seeds' first rollout, packed, against each collected alone; CartPole's lanes step their envs
    together (``step_together``, counted here), Pendulum's each its own."""
    from rltrain_service.agents import packed as packed_module

    together = []

    def counted(envs, actions):
        together.append(len(envs))
        return step_together(envs, actions)

    monkeypatch.setattr(packed_module, "step_together", counted)
    specs = [spec(seed, env) for seed in (0, 1, 2)]
    hp = AGENTS["ppo"].Hyperparameters.model_validate(specs[0].hyperparameters)
    solo, packed_runs = solo_runs(specs), solo_runs(specs)
    expected = []
    for run in solo:
        torch.set_rng_state(run.agent.torch_generator.get_state())  # the solo run samples from the global one
        collector = VectorCollector(make_vec_env(env, {}, hp.n_envs), run.agent.model, run.ctx, run.agent.seed)
        expected.append(collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda))
    model = PackedActorCritic([run.agent for run in packed_runs])
    lanes = [VectorCollector(make_vec_env(env, {}, hp.n_envs), run.agent.model, run.ctx, run.agent.seed)
             for run in packed_runs]
    got = collect_packed(model, lanes, [run.agent.torch_generator for run in packed_runs], hp.n_steps, hp.gamma,
                         hp.gae_lambda)
    for s, alone in enumerate(expected):
        for name in ("observations", "actions", "log_probs", "values", "advantages", "returns", "valid"):
            assert torch.equal(getattr(got, name)[s], getattr(alone, name)), name
        assert packed_runs[s].ctx.timesteps == solo[s].ctx.timesteps
        assert packed_runs[s].ctx.episodes == solo[s].ctx.episodes
    assert together == ([3] * hp.n_steps if env == "CartPole-v1" else [])
    assert sum(run.ctx.episodes for run in packed_runs) > 0  # episodes ended (and autoreset) within it


@pytest.mark.parametrize("env,overrides", [
    ("CartPole-v1", {}),
    ("CartPole-v1", {"ent_coef": 0.01, "clip_range_vf": 0.2, "target_kl": 0.002, "batch_size": 100}),
    ("Pendulum-v1", {"n_steps": 64, "batch_size": 48}),
])
def test_one_update_matches_solo_updates(env, overrides):
    specs = [spec(seed, env, hyperparameters=overrides) for seed in (0, 1, 2)]
    solo, packed_runs = solo_runs(specs), solo_runs(specs)
    hp = solo[0].agent.hp
    rollouts = []
    for run in solo:
        collector = VectorCollector(make_vec_env(env, {}, hp.n_envs), run.agent.model, run.ctx, run.agent.seed)
        rollouts.append(collector.collect(hp.n_steps, hp.gamma, hp.gae_lambda))
    # Different real-transition counts per seed: the packed update pads their last minibatches.
    assert len({int(r.valid.sum()) for r in rollouts}) > 1 or env == "Pendulum-v1"
    clips, rates = [0.2, 0.15, 0.1], [1e-3, 8e-4, 5e-4]
    expected = []
    for run, rollout, clip, rate in zip(solo, rollouts, clips, rates, strict=True):
        run.agent.set_learning_rate(rate)
        expected.append(run.agent._update(rollout, clip, torch.Generator().manual_seed(run.agent.seed)))
    model = PackedActorCritic([run.agent for run in packed_runs])
    rollout = Rollout(*(torch.stack(parts) for parts in zip(*rollouts, strict=True)))
    got = update_packed(model, hp, rollout, torch.tensor(clips).unsqueeze(1), torch.tensor(rates),
                        torch.tensor([True, True, True]), [torch.Generator().manual_seed(r.agent.seed)
                                                           for r in packed_runs])
    for s, (alone, run) in enumerate(zip(solo, packed_runs, strict=True)):
        for mine, theirs in zip(run.agent.model.parameters(), alone.agent.model.parameters(), strict=True):
            torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=2e-6)
        for name, value in expected[s].items():
            assert got[s][name] == pytest.approx(value, rel=1e-4, abs=1e-6), name


def _resident_mib() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_an_update_of_many_small_minibatches_leaves_the_heap_as_it_found_it():
    """A sweep's trial (256x256 nets, 4,096 samples in minibatches of 16: 256 steps an epoch) once grew
    the worker ~75 MB/s until ``memory_limit`` ended it: every minibatch's small kept statistics sat
    between its large freed gradient buffers, so glibc could neither reuse nor return them (0.5 GiB
    after 4 epochs here; the same seeds alone stay flat)."""
    hp = {"n_envs": 32, "n_steps": 128, "batch_size": 16, "hidden_sizes": [256, 256], "activation": "relu",
          "n_epochs": 4}
    runs = solo_runs([spec(seed, hyperparameters=hp) for seed in range(3)])
    model = PackedActorCritic([run.agent for run in runs])
    S, T = 3, 32 * 128
    g = torch.Generator().manual_seed(0)
    valid = torch.ones(S, T)
    valid[1, -7:] = 0  # one seed's last minibatch is padded
    rollout = Rollout(torch.randn(S, T, 4, generator=g), torch.randint(0, 2, (S, T), generator=g),
                      -torch.rand(S, T, generator=g), torch.randn(S, T, generator=g),
                      torch.randn(S, T, generator=g), torch.randn(S, T, generator=g), valid)
    fixed = (torch.full((S, 1), 0.2), torch.full((S,), 1e-4), torch.ones(S, dtype=torch.bool))
    params = runs[0].agent.hp
    update_packed(model, params.model_copy(update={"n_epochs": 1}), rollout, *fixed,
                  [torch.Generator().manual_seed(s) for s in range(S)])  # warm: buffers, allocator
    before = _resident_mib()
    stats = update_packed(model, params, rollout, *fixed, [torch.Generator().manual_seed(s) for s in range(S)])
    grown = _resident_mib() - before
    assert all(s is not None and np.isfinite(s["v_loss"]) for s in stats)
    assert grown < 100, f"the update left {grown:.0f} MiB more resident"


@pytest.mark.parametrize("max_grad_norm", [0.5, 1e9])
def test_packed_adam_equals_torch_adam_and_skips_inactive_seeds(max_grad_norm):
    """With clipping out of play (1e9) a packed seed's Adam step is its solo step bit for bit (the same
    fused kernel on the same numbers); where clipping bites, the norm rounds differently (module
    docstring, point 2)."""
    torch.manual_seed(0)
    specs = [spec(seed) for seed in (0, 1)]
    solo, packed_runs = solo_runs(specs), solo_runs(specs)
    model = PackedActorCritic([run.agent for run in packed_runs])
    for run in solo:
        run.agent.set_learning_rate(1e-3)
    for step in range(5):
        grads = [[torch.randn_like(p) for p in run.agent.model.parameters()] for run in solo]
        active = torch.tensor([True, step % 2 == 0])
        for s, run in enumerate(solo):
            if active[s]:
                for p, g in zip(run.agent.parameters, grads[s], strict=True):
                    p.grad = g.clone()
                clipped_adam_step(run.agent.optimizer, run.agent.parameters, max_grad_norm)
        flat = torch.stack([torch.cat([g.reshape(-1) for g in gs]) for gs in grads])
        model.adam_step(flat, torch.tensor([1e-3, 1e-3], dtype=torch.float64), active, max_grad_norm, (0.9, 0.999),
                        1e-5)
    exact = max_grad_norm > 1e6
    for alone, run in zip(solo, packed_runs, strict=True):
        for mine, theirs in zip(run.agent.model.parameters(), alone.agent.model.parameters(), strict=True):
            if exact:
                assert torch.equal(mine, theirs)
            torch.testing.assert_close(mine, theirs, rtol=1e-6, atol=1e-7)
        # The packed seed's optimizer state is its own torch Adam's: its checkpoints hold it.
        state = run.agent.optimizer.state_dict()["state"]
        theirs = alone.agent.optimizer.state_dict()["state"]
        assert float(state[0]["step"]) == float(theirs[0]["step"])
        if exact:
            assert torch.equal(state[0]["exp_avg_sq"], theirs[0]["exp_avg_sq"])
        torch.testing.assert_close(state[0]["exp_avg"], theirs[0]["exp_avg"], rtol=1e-6, atol=1e-8)


def test_packed_adam_equals_its_reference_and_skips_resting_seeds():
    """``adam_step`` (torch's fused kernel per seed, the fast path) against ``adam_reference`` (the rule
    as expressions over the packed buffers), over steps where some seeds rest, and gradients of every
    scale."""
    hp = {"hidden_sizes": [16, 16]}
    fast, reference = (PackedActorCritic([run.agent for run in solo_runs([spec(s, hyperparameters=hp)
                                                                           for s in range(3)])]) for _ in range(2))
    assert torch.equal(fast.flat, reference.flat)
    g = torch.Generator().manual_seed(0)
    for step in range(6):
        grads = torch.randn(fast.flat.shape, generator=g) * torch.logspace(-20, 1, fast.flat.shape[1])
        active = torch.tensor([True, step % 2 == 0, step != 1])
        lr = torch.tensor([1e-3, 3e-4, 2e-3], dtype=torch.float64)
        before = fast.flat.clone()
        fast.adam_step(grads.clone(), lr, active, 0.5, (0.9, 0.999), 1e-5)
        reference.adam_reference(grads.clone(), lr, active, 0.5, (0.9, 0.999), 1e-5)
        assert torch.equal(fast.flat[~active], before[~active])
        torch.testing.assert_close(fast.flat, reference.flat, rtol=1e-6, atol=1e-7)
        for mine, theirs in ((fast.exp_avg, reference.exp_avg), (fast.exp_avg_sq, reference.exp_avg_sq)):
            torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-30)
        assert torch.equal(fast.steps, reference.steps)
    assert fast.steps.tolist() == [6.0, 3.0, 5.0]
    # The seeds' own models and optimizers still see the packed buffers (views, not copies).
    first = next(iter(fast.agents[1].model.parameters()))
    assert first.data_ptr() == fast.params[0][1].data_ptr()
    assert fast.agents[1].optimizer.state[first]["step"].data_ptr() == fast.steps[1].data_ptr()


def test_a_pack_of_wide_networks_does_not_churn_the_heap():
    """Three 256x256 seeds' update once faulted in 6.7 million pages (its Adam made a dozen fresh
    (S, P) tensors a step, and glibc unmapped each) and ran 7x slower than one seed alone."""
    import resource

    hp = {"n_envs": 8, "n_steps": 16, "batch_size": 8, "hidden_sizes": [256, 256], "n_epochs": 2}
    runs = solo_runs([spec(seed, hyperparameters=hp) for seed in range(3)])
    model = PackedActorCritic([run.agent for run in runs])
    S, T = 3, 8 * 16
    g = torch.Generator().manual_seed(0)
    rollout = Rollout(torch.randn(S, T, 4, generator=g), torch.randint(0, 2, (S, T), generator=g),
                      -torch.rand(S, T, generator=g), torch.randn(S, T, generator=g),
                      torch.randn(S, T, generator=g), torch.randn(S, T, generator=g), torch.ones(S, T))
    fixed = (torch.full((S, 1), 0.2), torch.full((S,), 1e-4), torch.ones(S, dtype=torch.bool))
    shuffles = [torch.Generator().manual_seed(s) for s in range(S)]
    update_packed(model, runs[0].agent.hp, rollout, *fixed, shuffles)  # warm: buffers, allocator
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    update_packed(model, runs[0].agent.hp, rollout, *fixed, shuffles)  # 32 minibatch steps
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    # One step's temporaries are about 12 x 1.6 MB (400 pages each); faulting them all in again each
    # step would be ~150,000 faults here.
    assert faults < 20_000, f"{faults} page faults in 32 minibatch steps"


@pytest.mark.parametrize("env, env_kwargs, merged", [
    ("CartPole-v1", {}, True),  # the seeds' envs step as one CartPoleVectorEnv (packed.merged_cartpole)
    ("CartPole-v1", {"max_episode_steps": 12}, True),  # episodes cut by the time limit too
    ("Pendulum-v1", {}, False),  # each seed's own envs, one by one
])
def test_packed_evaluation_equals_each_seed_evaluated_alone(env, env_kwargs, merged):
    specs = [spec(seed, env, env_kwargs=env_kwargs, eval=EvalConfig(every_timesteps=1000, episodes=4))
             for seed in (0, 1, 2)]
    runs = solo_runs(specs)
    expected = [run._evaluate() for run in runs]
    model = PackedActorCritic([run.agent for run in runs])
    evaluations = [Evaluation(run.eval_envs, run.config.seed + EVAL_SEED_OFFSET) for run in runs]
    assert (merged_cartpole([e.envs for e in evaluations]) is not None) == merged
    assert evaluate_packed(model, [0, 1, 2], evaluations) == expected
    assert evaluate_packed(model, [2, 0], [evaluations[2], evaluations[0]]) == [expected[2], expected[0]]
    if merged and not env_kwargs:
        assert len({length for _, _, length in expected}) > 1  # the seeds' episodes end at different steps
    if env_kwargs:
        assert all(length == 12 for _, _, length in expected)  # every episode met the time limit


def test_envs_that_step_differently_are_not_merged():
    short, default = make_vec_env("CartPole-v1", {"max_episode_steps": 12}, 3), make_vec_env("CartPole-v1", {}, 3)
    for envs in (short, default):
        envs.reset(seed=0)
    assert merged_cartpole([short, default]) is None
    assert merged_cartpole([default]) is None  # one seed: nothing to merge


def test_packed_seeds_learn_cartpole_and_end_on_their_own():
    specs = [spec(seed, total_timesteps=100_000, stop_on_eval_return=475.0,
                  eval=EvalConfig(every_timesteps=2500, episodes=10)) for seed in range(4)]
    hooks = [Recorder() for _ in specs]
    ended: list[int] = []
    results = {}

    def finished(i, result):
        ended.append(i)
        results[i] = result

    run_packed_training(specs, hooks, [None] * len(specs), finished)
    assert sorted(ended) == [0, 1, 2, 3]
    assert all(results[i].solved for i in range(4)), {i: r.best_eval_return for i, r in results.items()}
    steps = [results[i].timesteps for i in range(4)]
    assert len(set(steps)) > 1  # each seed ended when it was solved, not when the pack did
    for h in hooks:
        assert [kind for kind, _, _ in h.checkpoints][-1] == "final"
        assert h.returns()
        # Each periodic evaluation is recorded at the step it fell due, as alone: the first past each
        # multiple of 2,500.
        evals = [t for kind, t, _ in h.metrics if kind == "eval"][:-1]  # the last one: the final evaluation
        assert [t // 2500 for t in evals] == list(range(1, len(evals) + 1))


def test_a_seed_that_finishes_makes_room_for_the_next_one():
    first, long = spec(0, total_timesteps=3000), spec(1, total_timesteps=12_000)
    later = spec(2, total_timesteps=3000)
    hooks = [Recorder(), Recorder(), Recorder()]
    asked: list[int] = []
    ended: list[int] = []
    results = {}

    def more(n):
        asked.append(n)
        return [(later, hooks[2], None)] if len(asked) == 1 else []

    def finished(i, result):
        ended.append(i)
        results[i] = result

    run_packed_training([first, long], hooks[:2], [None, None], finished, more)
    # The third seed took the first's place and finished while the long one still trained.
    assert ended == [0, 2, 1] and asked[0] == 1
    assert results[2].timesteps >= 3000 and results[1].timesteps >= 12_000
    assert hooks[2].returns() and hooks[2].checkpoints[-1][0] == "final"


def test_seeds_leaving_together_share_their_final_evaluation(monkeypatch):
    """Seeds that end unsolved in the same round (their budget spent) are evaluated once more at their
    end, as alone (``TrainingRun.finish``): all of them in one packed evaluation, not each on the solo
    path, with the same numbers. The same pack with that sharing turned off records the same metrics
    and checkpoints, bit for bit."""
    import rltrain_service.agents.packed as packed_module

    specs = [spec(seed, total_timesteps=2048, eval=EvalConfig(every_timesteps=1000, episodes=3)) for seed in (0, 1, 2)]
    solo_evaluations: list[int] = []
    solo_evaluate = TrainingRun._evaluate

    def counted(run):
        solo_evaluations.append(run.config.seed)
        return solo_evaluate(run)

    monkeypatch.setattr(TrainingRun, "_evaluate", counted)

    def train() -> tuple[list[Recorder], dict[int, object]]:
        hooks = [Recorder() for _ in specs]
        results: dict[int, object] = {}
        run_packed_training(specs, hooks, [None] * len(specs), lambda i, result: results.update({i: result}))
        return hooks, results

    shared, shared_results = train()
    # Every seed's last evaluation ran in the pack: none on the solo path.
    assert solo_evaluations == []
    ends = {result.timesteps for result in shared_results.values()}
    assert len(ends) == 3 and min(ends) >= 2048  # each its own count (autoresets are not steps), one round
    for h, result in zip(shared, (shared_results[i] for i in range(3)), strict=True):
        evals = [(t, v) for kind, t, v in h.metrics if kind == "eval"]
        assert evals[-1][0] == result.timesteps and h.checkpoints[-1][0] == "final"

    monkeypatch.setattr(packed_module, "_run_final_evaluations", lambda *args: None)
    alone, _ = train()
    assert sorted(solo_evaluations) == [0, 1, 2]
    for mine, theirs in zip(shared, alone, strict=True):
        strip = [[(kind, t, {k: v for k, v in values.items() if k != "eval_seconds" and k != "steps_per_second"})
                  for kind, t, values in h.metrics] for h in (mine, theirs)]
        assert strip[0] == strip[1]
        for (kind, tensors, metadata), (other_kind, other_tensors, other_metadata) in zip(
                mine.checkpoints, theirs.checkpoints, strict=True):
            assert kind == other_kind and metadata["context"] == other_metadata["context"]
            for name, value in tensors.items():
                assert np.array_equal(value, other_tensors[name]), name


def test_a_pack_of_one_trains_as_alone_bit_for_bit():
    config = spec(3, total_timesteps=4000, eval=EvalConfig(every_timesteps=2000, episodes=3))
    alone, packed = Recorder(), Recorder()
    expected = run_training(config, alone)
    results = []
    run_packed_training([config], [packed], [None], lambda i, result: results.append(result))
    assert results[0].timesteps == expected.timesteps and results[0].best_eval_return == expected.best_eval_return
    assert packed.returns() == alone.returns() and len(alone.returns()) > 20
    (kind, tensors, metadata), (_, expected_tensors, expected_metadata) = packed.checkpoints[-1], alone.checkpoints[-1]
    assert kind == "final" and tensors.keys() == expected_tensors.keys()
    for name, value in expected_tensors.items():  # weights, Adam's moments and steps, the random streams
        assert np.array_equal(tensors[name], value), name
    assert metadata["state"] == expected_metadata["state"]


def test_the_last_seed_of_a_pack_goes_on_alone():
    short, long = spec(0, total_timesteps=1500), spec(1, total_timesteps=6000)
    hooks = [Recorder(), Recorder()]
    results = {}
    run_packed_training([short, long], hooks, [None, None], lambda i, result: results.update({i: result}))
    assert sorted(results) == [0, 1] and results[1].timesteps >= 6000 > 1500 * 2 > results[0].timesteps
    _, tensors, metadata = hooks[1].checkpoints[-1]
    assert metadata["context"]["timesteps"] >= 6000 and hooks[1].returns()
    # Adam's step count goes on once per minibatch, alone as packed: one count per parameter again, all
    # equal, and no more than the updates' minibatches (a count shared by the parameters would have
    # grown by their number at every step alone).
    steps = {float(v) for name, v in tensors.items() if name.startswith("state.optimizer.") and name.endswith(".step")}
    updates = sum(1 for kind, _, _ in hooks[1].metrics if kind == "train")
    hp = long.hyperparameters
    most = updates * hp["n_epochs"] * -(-hp["n_envs"] * hp["n_steps"] // hp["batch_size"])
    assert len(steps) == 1 and updates < steps.pop() <= most
    # Its checkpoint resumes as any other.
    again = run_training(long.model_copy(update={"total_timesteps": 7000}), Recorder(), (tensors, metadata))
    assert again.timesteps >= 7000


def test_a_packed_checkpoint_resumes_alone_and_packed():
    specs = [spec(seed, total_timesteps=3000) for seed in (0, 1)]
    hooks = [Recorder() for _ in specs]
    run_packed_training(specs, hooks, [None, None], lambda i, r: None)
    kind, tensors, metadata = hooks[1].checkpoints[-1]
    assert kind == "final" and metadata["context"]["timesteps"] >= 3000
    # The checkpoint is an ordinary PPO checkpoint: it resumes alone ...
    longer = specs[1].model_copy(update={"total_timesteps": 4000})
    alone = Recorder()
    result = run_training(longer, alone, (tensors, metadata))
    assert result.timesteps >= 4000 and alone.returns()
    # ... and packed, from the same weights and optimizer state.
    runs = solo_runs([longer])
    runs[0].agent.load_policy_tensors(tensors)
    again = Recorder()
    run_packed_training([longer], [again], [(tensors, metadata)], lambda i, r: None)
    assert again.checkpoints[-1][2]["context"]["timesteps"] >= 4000
    # Both continued the same sampling stream from the checkpoint; a pack of one trains on the solo
    # path, so every episode agrees.
    assert again.returns() == alone.returns()


# Through the service: real serve, real workers.

server = module_server("serve-packed")


@pytest.fixture
def client(server):
    with Client(server.url, api_key=OPERATOR_KEY) as c:
        yield c


PACKED_JOB = {"agent": "ppo", "env": "CartPole-v1", "total_timesteps": 6000,
              "eval": {"every_timesteps": 2000, "episodes": 3}}


@pytest.mark.timeout(240)
def test_packed_group_trains_each_seed_as_its_own_job(client):
    group = client.submit_group(seeds=[0, 1, 2], pack=3, **PACKED_JOB)
    assert group.pack == 3
    done = client.wait_group(group.id, timeout=180, poll_interval=0.2)
    assert done.status["succeeded"] == 3, done.status
    jobs = [client.get(job_id) for job_id in done.job_ids]
    for job in jobs:  # claimed together, trained together
        assert sorted(job.manifest["packed_with"]) == sorted(set(done.job_ids) - {job.id})
    for job in jobs:
        assert job.progress.timesteps >= 6000
        evals = client.metrics(job.id, kind="eval")
        assert [m.timestep for m in evals][:3] == sorted(m.timestep for m in evals)[:3] and len(evals) >= 3
        kinds = {c.kind for c in client.checkpoints(job.id)}
        assert "final" in kinds
    # A packed seed's checkpoint acts like any other.
    actions = client.predict(jobs[0].id, [[0.0, 0.0, 0.0, 0.0], [0.1, 0.0, -0.1, 0.0]], checkpoint="latest")
    assert len(actions) == 2 and all(a in (0, 1) for a in actions)


@pytest.mark.timeout(240)
def test_a_packed_worker_takes_the_groups_next_seed_when_one_finishes(client):
    # 2 workers, packs of 2, 5 seeds, each stopping once solved: the fifth waits until a seed of either
    # pack has finished, and takes its place beside the one still training. The packs are (0, 2) and
    # (3, 4): in each, one seed solves at about 12.5k steps and the other trains on past 25k, so whichever
    # pack frees a place first, the fifth (seed 1) has a partner. (Seeds 0 and 1 solve at the same
    # rollout: packed together they would leave together, and the fifth would train alone.)
    group = client.submit_group(seeds=[0, 2, 3, 4, 1], pack=2, agent="ppo", env="CartPole-v1",
                                total_timesteps=100_000, stop_on_eval_return=475.0,
                                eval={"every_timesteps": 2500, "episodes": 10})
    done = client.wait_group(group.id, timeout=180, poll_interval=0.2)
    assert done.status["succeeded"] == 5, done.status
    jobs = {job_id: client.get(job_id) for job_id in done.job_ids}
    last = max(jobs.values(), key=lambda job: job.started_at)
    partners = [jobs[other] for other in last.manifest["packed_with"]]
    assert len(partners) == 1  # it joined a pack whose other seed was still training
    assert partners[0].started_at < last.started_at < partners[0].finished_at


@pytest.mark.timeout(240)
def test_cancel_one_packed_job_and_the_others_go_on(client):
    group = client.submit_group(seeds=[0, 1], pack=2, **{**PACKED_JOB, "total_timesteps": 60_000})
    wait_until(lambda: client.get(group.job_ids[0]).status == "running", 60, "the first job running")
    client.cancel(group.job_ids[0])
    client.wait_group(group.id, timeout=180, poll_interval=0.2)
    assert client.get(group.job_ids[0]).status == "cancelled"
    other = client.get(group.job_ids[1])
    assert other.status == "succeeded" and other.progress.timesteps >= 60_000


def test_pack_is_checked(client):
    with pytest.raises(ValidationFailed) as refused:
        client.submit_group(seeds=[0, 1], pack=2, agent="dqn", env="CartPole-v1", total_timesteps=1000)
    assert "pack" in str(refused.value)
    with pytest.raises(ValidationFailed) as refused:
        client.submit_group(seeds=[0, 1], pack=0, **PACKED_JOB)
    assert "pack" in str(refused.value)


@pytest.mark.timeout(240)
def test_a_sweep_packs_each_trials_seeds(client):
    sweep = client.submit_sweep(job={**PACKED_JOB, "total_timesteps": 3000}, n_trials=2, method="random", n_seeds=2,
                                pack=2, space={"learning_rate": {"type": "float", "low": 1e-4, "high": 1e-2,
                                                                 "log": True}})
    done = client.wait_sweep(sweep.id, timeout=180, poll_interval=0.2)
    assert done.trial_counts["complete"] == 2
    for trial in done.trials:
        group = client.group(trial.group_id)
        assert group.pack == 2 and group.status["succeeded"] == 2
        for job_id in group.job_ids:
            assert client.get(job_id).manifest["packed_with"] == [other for other in group.job_ids if other != job_id]
    with pytest.raises(ValidationFailed) as refused:
        client.submit_sweep(job={"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 1000}, n_trials=2,
                            method="random", n_seeds=2, pack=2,
                            space={"learning_rate": {"type": "float", "low": 1e-4, "high": 1e-2}})
    assert "pack" in str(refused.value)


@pytest.mark.timeout(300)
def test_packed_jobs_survive_kill_9_and_resume_from_their_checkpoints(tmp_path):
    env = {"RLTRAIN_LEASE_SECONDS": "2", "RLTRAIN_METRICS_FLUSH_INTERVAL": "0.1", "RLTRAIN_WARM_UP": "false"}
    server = start_server(tmp_path, workers=1, **env)
    job = {**PACKED_JOB, "total_timesteps": 80_000, "checkpoint": {"every_timesteps": 5000}}
    with Client(server.url, api_key=OPERATOR_KEY) as client:
        group = client.submit_group(seeds=[0, 1, 2], pack=3, **job)
        wait_until(lambda: all(any(c.kind == "periodic" for c in client.checkpoints(j)) for j in group.job_ids),
                   120, "a periodic checkpoint of each packed job")
    server.kill_all()
    restarted = start_server(tmp_path, workers=1, **env)
    try:
        with Client(restarted.url, api_key=OPERATOR_KEY) as client:
            done = client.wait_group(group.id, timeout=200, poll_interval=0.5)
            assert done.status["succeeded"] == 3, done.status
            for job_id in group.job_ids:
                finished = client.get(job_id)
                assert finished.attempts == 2 and finished.progress.timesteps >= 80_000
                assert finished.last_resume is not None and finished.last_resume.checkpoint_id is not None
                assert sorted(finished.manifest["packed_with"]) == sorted(set(group.job_ids) - {job_id})
    finally:
        restarted.stop()


@pytest.mark.parametrize("shape, dim", [((3, 40, 4), 0), ((3, 40), 0), ((3, 40, 2), 0), ((4, 3, 40), 1)])
def test_a_minibatch_gather_is_advanced_indexing_by_seed_and_sample(shape, dim):
    """``_gathered`` (one index_select) takes the elements ``x[seeds, mb]`` takes, the readable reference."""
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(shape, generator=generator)
    S, samples = shape[dim], shape[dim + 1]
    seeds = torch.arange(S).unsqueeze(1)
    mb = torch.stack([torch.randperm(samples, generator=generator)[:16] for _ in range(S)])
    rows = (seeds * samples + mb).reshape(-1)
    expected = x[seeds, mb] if dim == 0 else x[:, seeds, mb]
    assert torch.equal(_gathered(x, rows, dim), expected)
