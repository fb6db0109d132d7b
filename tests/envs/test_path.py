"""The path a TransfusorVehicle follows: from the vehicle's own state to lane keeping, smoothly."""

from __future__ import annotations

import numpy as np

from transfusor_env.envs.vehicles import complete_lane_change, fit_path, follow_path

DT = 1 / 15


def wiggly_lane_change(speed: float = 30.0, wiggle: float = 0.05) -> np.ndarray:
    """(15, 2) left lane change with a 1 Hz wiggle of ``wiggle`` metres, as samples carry."""
    t = np.arange(1, 16) * 0.4
    left = 3.75 / (1 + np.exp(-(t - 3.0) * 2)) + wiggle * np.sin(2 * np.pi * t)
    return np.stack([speed * t, left], axis=1)


def test_fit_path_meets_both_ends_exactly_and_the_knots_closely():
    times = np.linspace(0, 6, 16)
    u = times / 6  # a quintic "smootherstep": no lateral speed or acceleration at either end
    values = np.stack(
        [30 * times + 0.25 * times**2 - times**3 / 72, 3.75 * (6 * u**5 - 15 * u**4 + 10 * u**3)], axis=1
    )
    start = np.array([[0.0, 0.0], [30.0, 0.0], [0.5, 0.0]])
    end = np.array([[values[-1, 0], 3.75], [30.0 + 0.5 * 6 - 3 * 36 / 72, 0.0], [0.5 - 6 * 6 / 72, 0.0]])
    spline = fit_path(times, values, start, end)
    for nu in range(3):
        np.testing.assert_allclose(spline(0.0, nu), start[nu], atol=1e-8)
        np.testing.assert_allclose(spline(6.0, nu), end[nu], atol=1e-8)
    assert np.abs(spline(times) - values).max() < 0.02


def test_followed_path_is_continuous_at_the_start_and_the_hand_over():
    trajectory = wiggly_lane_change()
    grid, path, rate = follow_path(trajectory, 3.75, np.array([30.0, 0.0]), 0.0, DT)
    assert grid[0] == 0 and np.allclose(path[0], 0) and np.allclose(rate[0], [30.0, 0.0])
    assert abs(path[-1, 1] - 3.75) < 1e-6 and abs(rate[-1, 1]) < 1e-6  # heading back to the lane's
    # Lane keeping before (lateral 0) and after (the target centre): no step in lateral acceleration.
    lateral = np.concatenate([[0.0, 0.0], path[:, 1], [3.75, 3.75]])
    acceleration = np.diff(lateral, 2) / DT**2
    assert abs(acceleration[1]) < 0.1 and abs(acceleration[-2]) < 0.1
    # The 1 Hz wiggle of the sample is not followed: the interpolating spline turns it into
    # lateral accelerations of several m/s^2.
    assert np.abs(acceleration).max() < 1.5
    times, _, left = complete_lane_change(trajectory, 3.75)
    assert np.abs(np.interp(times, grid, path[:, 1]) - left).max() < 0.25
