"""The decimation of the Monte Carlo ground-truth metrics (`hj.decimated_steps`)."""

import numpy as np
import pytest

import hosmjax as hj

MASK = (1 << 64) - 1


def _splitmix64_finalizer(z: int) -> int:
    """splitmix64's output function on Python integers (an independent implementation)."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def test_one_step_per_block_from_the_documented_hash():
    every = 10
    steps = hj.decimated_steps(5000, every)
    assert steps.dtype == np.int64
    np.testing.assert_array_equal(steps // every, np.arange(5000))
    expect = [
        i * every + _splitmix64_finalizer(((i + 1) * 0x9E3779B97F4A7C15) & MASK) % every
        for i in range(200)
    ]
    np.testing.assert_array_equal(steps[:200], expect)


def test_offsets_are_uniform():
    n, every = 20000, 10
    counts = np.bincount(hj.decimated_steps(n, every) % every, minlength=every)
    sigma = np.sqrt(n * 0.1 * 0.9)
    assert np.all(np.abs(counts - n / every) < 5 * sigma), counts


@pytest.mark.parametrize("period", [2, 3, 4, 5, 6, 7])
def test_means_of_a_chattering_signal_are_not_aliased(period):
    """A signal of period 2-7 steps (the observer's chattering): its mean and mean square
    over the drawn steps are those over every step, to the sampling error of 20,000 draws;
    a fixed offset sees one or two phases where the period divides 10 or 20."""
    n, every = 20000, 10
    k = np.arange(n * every)
    s = np.cos(2 * np.pi * k / period + 0.3)
    drawn = s[hj.decimated_steps(n, every)]
    assert abs(drawn.mean() - s.mean()) < 0.03  # sampling error about 0.7 / sqrt(n) = 0.005
    assert abs(np.mean(drawn**2) - np.mean(s**2)) < 0.03
    fixed = [s[o::every] for o in range(every)]
    if every % period == 0:  # one phase: the mean of a fixed offset is s at that phase
        assert max(abs(f.mean() - s.mean()) for f in fixed) > 0.5
    if (2 * every) % period == 0 and every % period != 0:  # two opposite phases
        assert max(abs(np.mean(f**2) - np.mean(s**2)) for f in fixed) > 0.2


def test_bad_arguments_name_them():
    with pytest.raises(ValueError, match="every"):
        hj.decimated_steps(10, 0)
