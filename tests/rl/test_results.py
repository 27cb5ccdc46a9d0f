"""rl.results: the per-run return figure."""
import warnings

import numpy as np

from rl.results import plot_returns


def test_plot_returns_leaves_out_chunks_with_no_finished_episode(tmp_path):
    # Halfcheetah's 1000-step episodes finish no episode in the first chunks: those columns are
    # all-NaN and must neither warn ("Mean of empty slice") nor be drawn.
    steps = np.array([1000, 2000, 3000])
    returns = np.array([[np.nan, np.nan, 5.0], [np.nan, 2.0, 7.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_returns(tmp_path / "returns", steps, returns, "t")
    assert (tmp_path / "returns.png").stat().st_size > 0


def test_plot_returns_with_no_episode_at_all(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_returns(tmp_path / "returns", np.array([1000]), np.full((2, 1), np.nan), "t")
    assert (tmp_path / "returns.png").exists()
