"""rl.results: the per-run return figure."""
import warnings

import numpy as np
import pytest

from rl import results
from rl.results import plot_returns


@pytest.fixture
def drawn(monkeypatch):
    """The figures plot_returns hands to save_figure (and still saves), to read back what was drawn."""
    figures = []
    save = results.save_figure

    def keep(fig, *args, **kw):
        figures.append(fig)
        return save(fig, *args, **kw)

    monkeypatch.setattr(results, "save_figure", keep)
    return figures


def test_plot_returns_leaves_out_chunks_with_no_finished_episode(tmp_path, drawn):
    # Halfcheetah's 1000-step episodes finish no episode in the first chunks: those columns are
    # all-NaN and must neither warn ("Mean of empty slice") nor be drawn.
    steps = np.array([1000, 2000, 3000])
    returns = np.array([[np.nan, np.nan, 5.0], [np.nan, 2.0, 7.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_returns(tmp_path / "returns", steps, returns, "t")
    assert (tmp_path / "returns.png").stat().st_size > 0
    (ax,) = drawn[0].axes
    (line,) = ax.get_lines()
    np.testing.assert_array_equal(line.get_xdata(), [2000, 3000])  # the all-NaN first chunk left out
    # the mean over the seeds that have a return: chunk 2 only seed 1's 2.0, chunk 3 (5 + 7)/2
    np.testing.assert_allclose(line.get_ydata(), [2.0, 6.0])
    (band,) = ax.collections
    xy = band.get_paths()[0].vertices
    # ± std: 0 at chunk 2 (one seed), 1 at chunk 3 (5 and 7)
    assert set(xy[xy[:, 0] == 2000, 1]) == {2.0}
    assert (xy[xy[:, 0] == 3000, 1].min(), xy[xy[:, 0] == 3000, 1].max()) == pytest.approx((5.0, 7.0))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["mean over seeds", "± std"]
    assert (ax.get_title(), ax.get_xlabel(), ax.get_ylabel()) == ("t", "environment steps", "episodic return")


def test_plot_returns_with_no_episode_at_all(tmp_path, drawn):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plot_returns(tmp_path / "returns", np.array([1000]), np.full((2, 1), np.nan), "t")
    assert (tmp_path / "returns.png").stat().st_size > 0
    (ax,) = drawn[0].axes
    # nothing to draw: no curve, no band, no legend; the axes are still labelled
    assert ax.get_lines() == [] and len(ax.collections) == 0 and ax.get_legend() is None
    assert (ax.get_title(), ax.get_xlabel(), ax.get_ylabel()) == ("t", "environment steps", "episodic return")
