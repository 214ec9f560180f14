"""The report's plots (PNG): kymograph, series with fit and residuals, snap time against position.

Each function takes plain arrays and writes one PNG atomically (``slowkinks.io.atomic_path``).
matplotlib's object interface (``Figure``) is used, not pyplot: no global state, no GUI backend.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure

from slowkinks.io import atomic_path

DPI = 110


@dataclass(frozen=True)
class KinkLine:
    """A fitted kink for drawing: snap time ``t = t0_s + |x - x_origin| / speed``.

    ``x_origin_mm`` the touched cell's position, ``direction`` +1, -1 or 0 (both ways),
    ``ci95`` the speed's 95 % interval (mm/s), ``x_used_mm`` the positions the fit used.
    """

    speed_mm_s: float
    t0_s: float
    x_origin_mm: float
    direction: int
    ci95: tuple[float, float] | None
    x_used_mm: np.ndarray

    def times(self, x_mm: np.ndarray, speed: float | None = None) -> np.ndarray:
        """Snap time at positions ``x_mm`` on the kink's side(s), NaN elsewhere."""
        speed = self.speed_mm_s if speed is None else speed
        dx = np.asarray(x_mm, float) - self.x_origin_mm
        t = self.t0_s + np.abs(dx) / speed
        if self.direction:
            t = np.where(np.sign(dx) * self.direction >= 0, t, np.nan)
        return t


def _save(fig: Figure, path: str | os.PathLike) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI)


def kymograph(
    path: str | os.PathLike,
    t_s: np.ndarray,
    labels: np.ndarray,
    values: np.ndarray,
    *,
    t_snap_s: np.ndarray | None = None,
    t_snap_stderr_s: np.ndarray | None = None,
    kink: KinkLine | None = None,
    pitch_mm: float = 1.0,
    quantity: str = "lateral strain",
    label_name: str = "cell",
    title: str = "",
) -> None:
    """Cells (rows) against time, ``values`` (n_t, n_cells) in colour, snaps and kink on top.

    ``labels`` (n_cells,) the cell numbers; positions are ``(label - 1) * pitch_mm`` for the
    kink line. The colour scale is symmetric about 0 at the 99th percentile of |values| so
    that a few outliers do not wash it out.
    """
    t_s, labels, values = np.asarray(t_s, float), np.asarray(labels), np.asarray(values, float)
    fig = Figure(figsize=(8.0, 4.8), layout="constrained")
    ax = fig.add_subplot()
    finite = values[np.isfinite(values)]
    vmax = float(np.percentile(np.abs(finite), 99)) if finite.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    edges_t = _edges(t_s)
    edges_c = _edges(labels.astype(float))
    mesh = ax.pcolormesh(
        edges_t, edges_c, values.T, cmap="RdBu_r",
        norm=TwoSlopeNorm(0.0, -vmax, vmax), shading="flat", rasterized=True,
    )
    fig.colorbar(mesh, ax=ax, label=quantity, pad=0.01)
    if t_snap_s is not None:
        ok = np.isfinite(t_snap_s)
        xerr = None if t_snap_stderr_s is None else np.nan_to_num(t_snap_stderr_s)[ok]
        ax.errorbar(
            np.asarray(t_snap_s)[ok], labels[ok], xerr=xerr, fmt="o", ms=6, mfc="gold",
            mec="black", ecolor="black", capsize=2, label="snap", zorder=3,
        )
    if kink is not None:
        cells = np.linspace(labels.min(), labels.max(), 200)
        ax.plot(
            kink.times((cells - 1) * pitch_mm), cells, "k--", lw=1.5, zorder=2,
            label=f"kink {kink.speed_mm_s:.4g} mm/s",
        )
    ax.set_xlim(edges_t[0], edges_t[-1])
    ax.set_ylim(edges_c[0], edges_c[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel(label_name)
    if len(labels) <= 20:
        ax.set_yticks(labels)
    if t_snap_s is not None or kink is not None:
        ax.legend(loc="upper left", framealpha=0.85)
    ax.set_title(title or f"kymograph: {quantity} per {label_name}")
    _save(fig, path)


def series_with_fit(
    path: str | os.PathLike,
    t_s: np.ndarray,
    labels: np.ndarray,
    values: np.ndarray,
    model: np.ndarray | None,
    *,
    t_snap_s: np.ndarray | None = None,
    quantity: str = "lateral strain",
    label_name: str = "cell",
    model_name: str = "fit",
    title: str = "",
) -> None:
    """Each series (columns of ``values`` (n_t, n)) against time, its model and the residuals.

    ``model`` (n_t, n) may hold NaN columns for series without a model, or be None.
    """
    t_s, values = np.asarray(t_s, float), np.asarray(values, float)
    labels = np.asarray(labels)
    have_model = model is not None and np.isfinite(model).any()
    fig = Figure(figsize=(8.0, 6.4 if have_model else 4.4), layout="constrained")
    if have_model:
        ax, ax_res = fig.subplots(2, 1, sharex=True, height_ratios=[2.2, 1.0])
    else:
        ax, ax_res = fig.add_subplot(), None
    colours = _colours(len(labels))
    for j, label in enumerate(labels):
        ax.plot(t_s, values[:, j], ".", ms=2.5, color=colours[j], alpha=0.6,
                label=f"{label_name} {label}" if len(labels) <= 12 else None)
        if have_model and np.isfinite(model[:, j]).any():
            ax.plot(t_s, model[:, j], "-", lw=1.2, color="black", alpha=0.85,
                    label=model_name if j == 0 else None)
            ax_res.plot(t_s, values[:, j] - model[:, j], ".", ms=2, color=colours[j], alpha=0.6)
        if t_snap_s is not None and np.isfinite(t_snap_s[j]):
            ax.axvline(t_snap_s[j], color=colours[j], lw=0.6, ls=":")
    ax.axhline(0.0, color="grey", lw=0.5)
    ax.set_ylabel(quantity)
    ax.legend(loc="best", fontsize="small", ncol=2 if len(labels) > 6 else 1, framealpha=0.85)
    ax.set_title(title or f"{quantity} against time with the {model_name}")
    if ax_res is not None:
        res = values - model
        rms = float(np.sqrt(np.nanmean(res**2)))
        ax_res.axhline(0.0, color="grey", lw=0.5)
        ax_res.set_ylabel("data - fit")
        ax_res.set_title(f"residuals (RMS {rms:.3g})", fontsize="medium")
        ax_res.set_xlabel("time (s)")
    else:
        ax.set_xlabel("time (s)")
    _save(fig, path)


def snap_times(
    path: str | os.PathLike,
    x_mm: np.ndarray,
    t_snap_s: np.ndarray,
    t_snap_stderr_s: np.ndarray | None,
    kink: KinkLine | None,
    *,
    labels: np.ndarray | None = None,
    title: str = "",
) -> None:
    """Snap time against position: the cells the speed fit used, the others hollow, the fitted
    line and the band its 95 % speed interval sweeps about the centre of the used cells."""
    x_mm, t_snap_s = np.asarray(x_mm, float), np.asarray(t_snap_s, float)
    have_line = kink is not None and np.isfinite(kink.speed_mm_s) and kink.speed_mm_s > 0
    fig = Figure(figsize=(7.0, 6.0 if have_line else 4.6), layout="constrained")
    if have_line:
        ax, ax_res = fig.subplots(2, 1, sharex=True, height_ratios=[2.2, 1.0])
    else:
        ax = fig.add_subplot()
    used = np.zeros(len(x_mm), bool) if kink is None else np.isin(x_mm, kink.x_used_mm)
    err = None if t_snap_stderr_s is None else np.nan_to_num(np.asarray(t_snap_stderr_s, float))
    for mask, name in ((used, "used in the speed fit"), (~used, "not used")):
        ok = mask & np.isfinite(t_snap_s)
        if ok.any():
            ax.errorbar(x_mm[ok], t_snap_s[ok], yerr=None if err is None else err[ok],
                        label=name, **_marker_style(mask is used))
    if labels is not None:
        for x, t, lab in zip(x_mm, t_snap_s, labels, strict=True):
            if np.isfinite(t):
                ax.annotate(str(lab), (x, t), textcoords="offset points", xytext=(4, -10),
                            fontsize="x-small", color="grey")
    if have_line:
        xs = np.linspace(x_mm.min(), x_mm.max(), 300)
        line = kink.times(xs)
        band = None
        text = f"fit: {kink.speed_mm_s:.4g} mm/s"
        if kink.ci95 is not None and all(np.isfinite(kink.ci95)) and min(kink.ci95) > 0:
            lo, hi = kink.ci95
            # pivot the slope about the centroid of the used cells, where the fit is tightest
            xc = np.array([float(np.mean(kink.x_used_mm))])
            ends = [kink.times(xs, speed=v) - kink.times(xc, speed=v) + kink.times(xc)
                    for v in (lo, hi)]
            band = np.fmin(*ends), np.fmax(*ends)
            ax.fill_between(xs, *band, color="tab:orange", alpha=0.3,
                            label="95 % interval of the speed")
            text += f" (95 %: {lo:.4g} to {hi:.4g})"
        ax.plot(xs, line, "-", color="tab:orange", lw=1.5, label=text)
        _snap_residuals(ax_res, x_mm, t_snap_s - kink.times(x_mm), err, used, xs,
                        None if band is None else (band[0] - line, band[1] - line))
    else:
        ax.set_xlabel("position along the strip (mm)")
    ax.set_ylabel("snap time (s)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small", framealpha=0.85)
    else:
        ax.text(0.5, 0.5, "no cell snapped", transform=ax.transAxes, ha="center")
    ax.set_title(title or "snap time against position")
    _save(fig, path)


def _marker_style(filled: bool) -> dict:
    return dict(fmt="o", ms=6, mfc="tab:blue" if filled else "white", mec="tab:blue",
                ecolor="tab:blue", capsize=2)


def _snap_residuals(ax, x_mm, residual, err, used, xs, band) -> None:
    """Snap time minus the fitted line, scaled to the cells the fit used; cells far off the
    line (the touched cell, the free ends) are drawn as arrows at the edge with their value."""
    err = np.zeros_like(residual) if err is None else err
    ok = np.isfinite(residual)
    reach = np.abs(residual[ok & used]) + err[ok & used]
    if band is not None:
        reach = np.append(reach, np.abs(np.concatenate(band)))
    lim = 1.6 * float(reach.max()) if reach.size and reach.max() > 0 else 1.0
    inside = ok & (np.abs(residual) <= lim)
    for mask in (used, ~used):
        sel = inside & mask
        if sel.any():
            ax.errorbar(x_mm[sel], residual[sel], yerr=err[sel], **_marker_style(mask is used))
    for x, r in zip(x_mm[ok & ~inside], residual[ok & ~inside], strict=True):
        edge = 0.9 * lim * np.sign(r)
        ax.plot(x, edge, "^" if r > 0 else "v", color="tab:blue", mfc="white", ms=8)
        # the value under an arrow at the top, over one at the bottom: inside the axes
        ax.annotate(f"{r:+.3g} s", (x, edge), textcoords="offset points",
                    xytext=(0, -13 if r > 0 else 7), ha="center", fontsize="x-small",
                    color="tab:blue")
    if band is not None:
        ax.fill_between(xs, *band, color="tab:orange", alpha=0.3)
    ax.axhline(0.0, color="tab:orange", lw=1.0)
    ax.set_ylim(-lim, lim)
    ax.set_ylabel("snap time - fit (s)")
    ax.set_xlabel("position along the strip (mm)")


def _edges(centres: np.ndarray) -> np.ndarray:
    """Cell edges for pcolormesh from (possibly uneven) centres."""
    if len(centres) == 1:
        return np.array([centres[0] - 0.5, centres[0] + 0.5])
    mid = 0.5 * (centres[1:] + centres[:-1])
    return np.concatenate([[2 * centres[0] - mid[0]], mid, [2 * centres[-1] - mid[-1]]])


def _colours(n: int) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["viridis"](np.linspace(0.0, 0.9, max(n, 1)))
