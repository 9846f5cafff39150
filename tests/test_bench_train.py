"""``rfusion bench train``'s target: issue 42's travel, p90-per-axis and median gates."""

from __future__ import annotations

import numpy as np

from rfusion_jax.bench.train import held_out_figures, meets_target


def _episodes(travel: float, err_cm: np.ndarray) -> dict:
    """Finished episodes with the same travel and these errors (cm) on x and y, half on z."""
    e = np.asarray(err_cm, np.float32) / 100.0
    one = np.ones(e.size, np.float32)
    return {
        "finished": one,
        "travel_m": travel * one,
        "error_m": e,
        "error_x_m": e,
        "error_y_m": e,
        "error_z_m": 0.5 * e,
        "success": one,
        "vantage_points": 8 * one,
    }


GOOD = np.linspace(0.1, 1.6, 10)  # median 0.85 cm, p90 1.45 cm


def test_held_out_figures_and_the_target_by_hand():
    fig = held_out_figures(_episodes(1.0, GOOD), array_travel_m=2.5)
    assert np.isclose(fig["travel_ratio"], 0.4)
    want = float(np.percentile(GOOD, 90))  # 1.45 cm, as numpy interpolates it
    assert np.isclose(want, 1.45) and np.isclose(fig["p90_cm"]["y"], want)
    assert np.isclose(fig["p90_worst_cm"], want) and np.isclose(fig["p90_cm"]["z"], want / 2)
    assert np.isclose(fig["median_error_cm"], 0.85)
    assert meets_target(fig)
    assert not meets_target(held_out_figures(_episodes(1.25, GOOD), 2.5))  # 0.5x: too long
    tail = np.r_[GOOD[:8], 4.0, 5.0]  # median 0.85 cm, p90 4.1 cm
    assert not meets_target(held_out_figures(_episodes(1.0, tail), 2.5))
    assert not meets_target(held_out_figures(_episodes(1.0, GOOD + 0.2), 2.5))  # median 1.05
    unfinished = {**_episodes(1.0, GOOD), "finished": np.zeros(10, np.float32)}
    assert not meets_target(held_out_figures(unfinished, 2.5))
