"""Compiled random draws and the small-turn rotation against numpy and libm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from agents.mpc.kernels import TURN_SERIES_LIMIT, turned
from agents.mpc.solver import robot_rng
from agents.mpc.streams import draw_uniform, store_stream_states, stream_states


def test_draws_are_the_bits_of_generator_random_and_leave_each_generator_where_its_own_would() -> (
    None
):
    rngs = [robot_rng(7, j) for j in range(3)]
    twins = [robot_rng(7, j) for j in range(3)]
    twins[1].random(5)  # the rows need not start level
    rngs[1].random(5)
    streams = stream_states(rngs)
    out = np.empty((3, 2, 50, 10, 2))
    for _ in range(2):
        draw_uniform(streams, out)
        for row, twin in zip(out, twins, strict=True):
            assert np.array_equal(row, twin.random((2, 50, 10, 2)))
    store_stream_states(rngs, streams)
    for rng, twin in zip(rngs, twins, strict=True):
        assert np.array_equal(rng.random(4), twin.random(4))
        assert rng.integers(1 << 40) == twin.integers(1 << 40)


def test_a_stream_that_is_not_pcg64_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="PCG64, not MT19937"):
        stream_states([np.random.Generator(np.random.MT19937(1))])


@njit
def _turned(theta, turn):
    return turned(theta + turn, math.cos(theta), math.sin(theta), turn)


def test_small_turns_rotate_to_within_a_few_ulps_of_libm_and_large_ones_are_libm() -> None:
    rng = np.random.default_rng(3)
    thetas = rng.uniform(-4.0, 4.0, 2000)
    turns = rng.uniform(-TURN_SERIES_LIMIT, TURN_SERIES_LIMIT, 2000)
    for theta, turn in zip(thetas, turns, strict=True):
        c, s = _turned(theta, turn)
        assert abs(c - math.cos(theta + turn)) <= 1e-15
        assert abs(s - math.sin(theta + turn)) <= 1e-15
    for theta, turn in ((0.3, 0.6), (-2.0, -1.5), (1.0, TURN_SERIES_LIMIT * 1.01)):
        assert _turned(theta, turn) == (math.cos(theta + turn), math.sin(theta + turn))
