"""The seed document's tables: epsilon schedules (1,000 episodes) and discounted returns.

The seed prints its epsilon table to four decimals. Three of its columns' cells do not follow from the
seed's own definitions (which are the spec): the exponential column is one unit high in the fourth
decimal at episodes 100-800, linear at 999 prints 0.0109 where 1 - 0.99 * 999 / 1000 = 0.01099 rounds
to 0.0110, and step at 999 prints 0.0313 = 0.5**5 where 999 // 200 = 4 gives 0.0625. Those cells are
listed in SEED_MISPRINTS with the value the definitions give, and the test checks both facts.
"""

import pytest

from rltrain_service.agents.schedules import (
    EpsilonSchedule,
    discounted_returns,
    exponential_decay,
    linear_decay,
    step_decay,
)

SEED_EPSILON_TABLE = {  # episode: (linear, exponential, step), as printed in the seed
    0: ("1.0000", "1.0000", "1.0000"),
    100: ("0.9010", "0.6059", "1.0000"),
    200: ("0.8020", "0.3671", "0.5000"),
    400: ("0.6040", "0.1348", "0.2500"),
    600: ("0.4060", "0.0495", "0.1250"),
    800: ("0.2080", "0.0182", "0.0625"),
    999: ("0.0109", "0.0100", "0.0313"),
}

# (episode, column): what the seed's definitions give instead of the printed value.
SEED_MISPRINTS = {
    (100, "exponential"): "0.6058",
    (200, "exponential"): "0.3670",
    (400, "exponential"): "0.1347",
    (600, "exponential"): "0.0494",
    (800, "exponential"): "0.0181",
    (999, "linear"): "0.0110",
    (999, "step"): "0.0625",
}


def ours(episode: int) -> dict[str, str]:
    return {
        "linear": f"{linear_decay(episode, 1000):.4f}",
        "exponential": f"{exponential_decay(episode):.4f}",
        "step": f"{step_decay(episode):.4f}",
    }


@pytest.mark.parametrize("episode", sorted(SEED_EPSILON_TABLE))
def test_epsilon_schedules_reproduce_the_seed_table(episode):
    printed = dict(zip(("linear", "exponential", "step"), SEED_EPSILON_TABLE[episode], strict=True))
    computed = ours(episode)
    for column, value in printed.items():
        expected = SEED_MISPRINTS.get((episode, column), value)
        assert computed[column] == expected, (episode, column)
        if (episode, column) in SEED_MISPRINTS:
            # A misprint is off by at most one unit in the last printed place, except step at 999.
            assert value != expected


def test_misprints_are_rounding_sized_except_the_step_column():
    for (episode, column), right in SEED_MISPRINTS.items():
        printed = dict(zip(("linear", "exponential", "step"), SEED_EPSILON_TABLE[episode], strict=True))[column]
        if column != "step":
            assert abs(float(printed) - float(right)) <= 1.0001e-4


def test_epsilon_schedule_object_matches_the_functions():
    linear = EpsilonSchedule("linear", 1.0, 0.01, fraction=1.0)
    exponential = EpsilonSchedule("exponential", 1.0, 0.01, decay_rate=0.995)
    step = EpsilonSchedule("step", 1.0, 0.01, drop_rate=0.5, drop_every=200)
    for episode in (0, 100, 200, 400, 600, 800, 999):
        assert linear.value(episode, episode / 1000) == linear_decay(episode, 1000)
        assert exponential.value(episode, 0.0) == exponential_decay(episode)
        assert step.value(episode, 0.0) == step_decay(episode)
    half = EpsilonSchedule("linear", 1.0, 0.05, fraction=0.5)
    assert half.value(0, 0.25) == pytest.approx(0.525)
    assert half.value(0, 0.5) == pytest.approx(0.05)
    assert half.value(0, 1.0) == 0.05


SEED_RETURNS = {  # gamma: the seed's printed returns for five rewards of 1.0, rounded to 3 places
    0.0: [1.0, 1.0, 1.0, 1.0, 1.0],
    0.5: [1.938, 1.875, 1.75, 1.5, 1.0],
    0.9: [4.095, 3.439, 2.71, 1.9, 1.0],
    0.99: [4.901, 3.94, 2.97, 1.99, 1.0],
    1.0: [5.0, 4.0, 3.0, 2.0, 1.0],
}


@pytest.mark.parametrize("gamma", sorted(SEED_RETURNS))
def test_discounted_returns_reproduce_the_seed_table(gamma):
    returns = discounted_returns([1.0] * 5, gamma)
    assert [round(g, 3) for g in returns] == SEED_RETURNS[gamma]


def test_discounted_returns_hand_computed():
    assert discounted_returns([0, 0, 0, 0, 10], 0.9)[0] == pytest.approx(6.561)
    assert discounted_returns([1, 2, 3], 0.5) == pytest.approx([1 + 0.5 * (2 + 0.5 * 3), 2 + 0.5 * 3, 3])
    assert discounted_returns([], 0.9) == []
