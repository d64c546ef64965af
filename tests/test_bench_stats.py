"""The benchmark's median: an unsolved run (None) ranks slower than every solved one."""

from bench.common import median


def test_an_unsolved_run_counts_as_the_slowest():
    assert median([3.0, None, 1.0, 2.0, 5.0]) == 3.0  # 1, 2, 3, 5, unsolved
    assert median([1.0, 2.0, None, 4.0]) == 3.0  # even count: mean of the middle two, both solved


def test_the_median_is_unknown_when_the_middle_run_is_unsolved():
    assert median([None, None, 1.0]) is None
    assert median([1.0, None, None, 4.0]) is None
    assert median([]) is None
