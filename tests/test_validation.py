"""Bad input: every malformed job spec is a 4xx whose message names the problem, and creates no job."""

from __future__ import annotations

import json

import pytest

API = "/api/v1"
OK = {"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 1000}


def spec(**changes):
    out = dict(OK)
    for key, value in changes.items():
        if value is ...:
            out.pop(key, None)
        else:
            out[key] = value
    return out


BAD_SPECS = [
    # (description, body, status, words the message must contain)
    ("unknown agent, close to a real one", spec(agent="dqm"), 422, ["agent", "dqm", "did you mean 'dqn'"]),
    ("unknown agent", spec(agent="alphazero"), 422, ["agent", "alphazero"]),
    ("unknown env, close to a real one", spec(env="CartPole-v0"), 422, ["env", "did you mean 'CartPole-v1'"]),
    ("module:Env id", spec(env="os:system"), 422, ["env", "os:system"]),
    ("entry-point path id", spec(env="gymnasium.envs.classic_control:CartPoleEnv"), 422, ["env"]),
    ("unknown hyperparameter", spec(hyperparameters={"lerning_rate": 0.1}), 422,
     ["hyperparameters.lerning_rate", "did you mean 'learning_rate'"]),
    ("negative learning rate", spec(hyperparameters={"learning_rate": -1.0}), 422, ["hyperparameters.learning_rate"]),
    ("huge buffer", spec(hyperparameters={"buffer_size": 10**12}), 422, ["hyperparameters.buffer_size"]),
    ("NaN gamma", '{"agent": "dqn", "env": "CartPole-v1", "total_timesteps": 1000, "hyperparameters": {"gamma": NaN}}',
     422, ["gamma"]),
    ("Infinity timesteps", '{"agent": "dqn", "env": "CartPole-v1", "total_timesteps": Infinity}', 422,
     ["total_timesteps"]),
    ("string batch size", spec(hyperparameters={"batch_size": "64"}), 422, ["hyperparameters.batch_size"]),
    ("float batch size", spec(hyperparameters={"batch_size": 64.5}), 422, ["hyperparameters.batch_size"]),
    ("bool where int", spec(total_timesteps=True), 422, ["total_timesteps"]),
    ("list of hidden sizes too wide", spec(hyperparameters={"hidden_sizes": [10**6]}), 422, ["hidden_sizes"]),
    ("no budget", spec(total_timesteps=...), 422, ["total_timesteps", "total_episodes"]),
    ("negative timesteps", spec(total_timesteps=-5), 422, ["total_timesteps"]),
    ("timesteps over the limit", spec(total_timesteps=10**12), 422, ["total_timesteps"]),
    ("zero episodes", spec(total_timesteps=..., total_episodes=0), 422, ["total_episodes"]),
    ("negative seed", spec(seed=-1), 422, ["seed"]),
    ("seed too large", spec(seed=2**70), 422, ["seed"]),
    ("unknown top-level key", spec(learning_rate=0.1), 422, ["learning_rate", "unknown field"]),
    ("unknown env kwarg", spec(env_kwargs={"gravity": 3}), 422, ["env_kwargs.gravity", "unknown field"]),
    ("bad env kwarg value", {"agent": "q_learning", "env": "GridWorld-v0", "total_episodes": 5,
                             "env_kwargs": {"size": 1000}}, 422, ["env_kwargs.size"]),
    ("agent cannot handle the env", {"agent": "dqn", "env": "Pendulum-v1", "total_timesteps": 100}, 422,
     ["agent", "Discrete", "Box"]),
    ("too many bins", {"agent": "q_learning", "env": "Acrobot-v1", "total_episodes": 5,
                       "hyperparameters": {"bins": 200}}, 422, ["hyperparameters.bins"]),
    ("binning an unbounded space without bounds", {"agent": "q_learning", "env": "CartPole-v1", "total_episodes": 5,
                                                   "hyperparameters": {"obs_low": None}}, 422,
     ["hyperparameters.obs_low", "unbounded"]),
    ("wrong number of bin bounds", {"agent": "q_learning", "env": "CartPole-v1", "total_episodes": 5,
                                    "hyperparameters": {"obs_low": [0.0]}}, 422, ["hyperparameters.obs_low"]),
    ("zero eval episodes", spec(eval={"every_timesteps": 100, "episodes": 0}), 422, ["eval.episodes"]),
    ("keep_last zero", spec(checkpoint={"every_timesteps": 100, "keep_last": 0}), 422, ["checkpoint.keep_last"]),
    ("checkpoint every 0 seconds", spec(checkpoint={"every_seconds": 0}), 422, ["checkpoint.every_seconds"]),
    ("hyperparameters not an object", spec(hyperparameters=[1, 2]), 422, ["hyperparameters"]),
    ("body is a list", [OK], 422, ["body"]),
    ("body is not JSON", "{not json", 422, ["body", "invalid json"]),
    ("name with control characters", spec(name="a\x00b"), 422, ["name"]),
    ("too many tags", spec(tags=[str(i) for i in range(50)]), 422, ["tags"]),
    ("agent not a string", spec(agent=5), 422, ["agent"]),
    ("multi-megabyte body", spec(name="x" * 5_000_000), 413, ["larger than"]),
]


@pytest.mark.parametrize("description, body, status, words", BAD_SPECS, ids=[b[0] for b in BAD_SPECS])
def test_bad_job_spec_is_a_clear_4xx_and_creates_nothing(api, description, body, status, words):
    content = body if isinstance(body, str) else json.dumps(body)
    response = api.post(f"{API}/jobs", content=content, headers={"content-type": "application/json"})
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] in ("validation_failed", "payload_too_large")
    for word in words:
        assert word.lower() in error["message"].lower(), (word, error["message"])
    assert api.get(f"{API}/jobs").json()["data"] == []


def test_a_large_body_without_content_length_is_refused_too(api):
    def chunks():
        for _ in range(40):
            yield b"x" * 100_000

    response = api.post(f"{API}/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413
