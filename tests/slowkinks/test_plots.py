"""The report's plots: the kink line's geometry, readable PNGs, nothing half-written."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slowkinks import plots
from slowkinks.plots import KinkLine


def test_kink_line_times_follow_each_arm():
    line = KinkLine(10.0, 2.0, 30.0, +1, (9.0, 11.0), np.array([50.0, 60.0]))
    t = line.times(np.array([0.0, 30.0, 50.0, 80.0]))
    assert np.isnan(t[0])  # behind the origin of a kink running to higher cells
    np.testing.assert_allclose(t[1:], [2.0, 4.0, 7.0])
    both = KinkLine(10.0, 2.0, 30.0, 0, None, np.array([0.0]))
    np.testing.assert_allclose(both.times(np.array([10.0, 50.0])), [4.0, 4.0])
    np.testing.assert_allclose(line.times(np.array([80.0]), speed=5.0), [12.0])


def _fronts(n_cells=12, pitch=13.0, speed=15.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(300) / 30.0
    cells = np.arange(1, n_cells + 1)
    x = (cells - 1) * pitch
    t_snap = 2.0 + x / speed
    model = -0.05 * (1 + np.tanh((t[:, None] - t_snap[None, :]) / 0.4))
    return t, cells, x, t_snap, model, model + rng.normal(0, 0.002, model.shape)


def _image(path):
    img = cv2.imread(str(path))
    assert img is not None, f"{path} is not a readable PNG"
    return img


def test_plots_write_readable_pngs(tmp_path):
    t, cells, x, t_snap, model, data = _fronts()
    used = x[3:-2]
    kink = KinkLine(15.0, 2.0, 0.0, 1, (14.6, 15.4), used)
    err = np.full(len(cells), 0.02)
    plots.kymograph(tmp_path / "k.png", t, cells, data, t_snap_s=t_snap, t_snap_stderr_s=err,
                    kink=kink, pitch_mm=13.0)
    plots.series_with_fit(tmp_path / "s.png", t, cells, data, model, t_snap_s=t_snap)
    plots.snap_times(tmp_path / "t.png", x, t_snap, err, kink, labels=cells)
    # a cell clip: two pairs, one without a model, no kink
    psi_model = np.column_stack([15 - 30 / (1 + np.exp(-(t - 5))), np.full(t.size, np.nan)])
    psi = psi_model + 0.1
    psi[:, 1] = -12.0
    plots.series_with_fit(tmp_path / "p.png", t, np.array([1, 2]), psi, psi_model,
                          quantity="psi (deg)", label_name="pair")
    plots.snap_times(tmp_path / "n.png", x, np.full(len(x), np.nan), None, None)
    for name, height in (("k", 4.8), ("s", 6.4), ("t", 6.0), ("p", 6.4), ("n", 4.6)):
        img = _image(tmp_path / f"{name}.png")
        assert img.shape[0] == pytest.approx(height * plots.DPI, abs=2)
        assert img.std() > 10  # not blank
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.png", "n.png", "p.png", "s.png",
                                                          "t.png"]


def test_kymograph_shows_strain_in_colour(tmp_path):
    """The snapped region (strain -0.1) is blue, the unsnapped (0) near white, in the image."""
    t, cells, _, _, model, _ = _fronts()
    plots.kymograph(tmp_path / "k.png", t, cells, model)
    img = _image(tmp_path / "k.png").astype(float)
    blue = (img[..., 0] > img[..., 2] + 60).mean()
    assert 0.1 < blue < 0.6


def test_failed_plot_leaves_no_file(tmp_path, monkeypatch):
    def boom(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots.Figure, "savefig", boom)
    t, cells, _, _, model, _ = _fronts()
    with pytest.raises(KeyboardInterrupt):
        plots.kymograph(tmp_path / "k.png", t, cells, model)
    assert list(tmp_path.iterdir()) == []
