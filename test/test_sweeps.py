"""Segmentation into sweep passes: reversals under jitter and dwell, fed at once or incrementally."""
import math

import numpy as np
import pytest

from lidar_sweep.sweeps import ReversalDetector, find_reversals, pass_index


def triangle(t, period=12.0, amplitude=math.radians(90)):
    return amplitude * (2 / math.pi) * np.arcsin(np.sin(2 * math.pi * t / period))


def test_reversals_of_a_triangle_with_jitter():
    t = np.arange(0.0, 20.0, 0.02)
    angles = triangle(t) + np.random.default_rng(0).normal(0, math.radians(0.2), t.size)
    np.testing.assert_allclose(find_reversals(t, angles), [3.0, 9.0, 15.0], atol=0.1)


def test_dwell_puts_the_reversal_in_the_middle_of_the_dwell():
    t = np.arange(0.0, 20.0, 0.02)
    # Clipped at ±75°: the servo sits at each end from 2.5 to 3.5 s, 8.5 to 9.5 s, 14.5 to 15.5 s.
    angles = np.clip(triangle(t), -math.radians(75), math.radians(75))
    angles += np.random.default_rng(1).normal(0, math.radians(0.05), t.size)
    np.testing.assert_allclose(find_reversals(t, angles), [3.0, 9.0, 15.0], atol=0.05)


def test_starting_at_an_extreme_and_moving_away():
    t = np.arange(0.0, 10.0, 0.02)
    angles = triangle(t + 3.0)     # starts at +90° moving down: the first sample is no reversal found
    np.testing.assert_allclose(find_reversals(t, angles), [6.0], atol=0.05)
    angles = triangle(t + 2.0)     # rises to +90° at t = 1 first
    np.testing.assert_allclose(find_reversals(t, angles), [1.0, 7.0], atol=0.05)


def test_incremental_feeding_gives_the_same_reversals():
    t = np.arange(0.0, 40.0, 0.02)
    angles = triangle(t, period=7.0) + np.random.default_rng(2).normal(0, math.radians(0.3), t.size)
    whole = find_reversals(t, angles)
    detector = ReversalDetector()
    for start in range(0, t.size, 37):
        detector.feed(t[start:start + 37], angles[start:start + 37])
        # Everything before settled_until is final: no reversal is ever found before it later.
        settled = detector.settled_until
        assert all(r <= settled for r in detector.reversals)
    np.testing.assert_array_equal(detector.reversals, whole)


def test_jitter_below_hysteresis_is_no_reversal():
    t = np.arange(0.0, 5.0, 0.02)
    angles = 0.5 * t + np.random.default_rng(3).normal(0, math.radians(0.4), t.size)
    assert find_reversals(t, angles).size == 0


def test_old_and_nan_samples_are_ignored():
    detector = ReversalDetector()
    detector.feed([0.0, 1.0], [0.0, 0.5])
    detector.feed([0.5, 2.0], [5.0, float("nan")])
    assert detector.last_time == 1.0


def test_pass_index():
    np.testing.assert_array_equal(pass_index([3.0, 9.0], [0.0, 3.0, 5.0, 9.5]), [0, 1, 1, 2])


def test_bad_hysteresis():
    with pytest.raises(ValueError):
        ReversalDetector(0.0)
