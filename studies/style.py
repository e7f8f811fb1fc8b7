"""One figure style for every study: headless, labelled axes with units, PNG and PDF side by side."""
from __future__ import annotations

import numpy as np


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as p

    p.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3, "font.size": 9,
                       "axes.titlesize": 9, "legend.fontsize": 8})
    return p


def figure_bytes(fig, formats=("png",)) -> list:
    """[(extension, file bytes)] of the figure in each format ("png", "pdf"), laid out with tight_layout; the
    figure is closed. (The bytes savefig writes to a file of that name: no file name enters them.)"""
    import io

    import matplotlib.pyplot as p

    fig.tight_layout()
    blobs = []
    for fmt in formats:
        buf = io.BytesIO()
        fig.savefig(buf, format=fmt)
        blobs.append(("." + fmt, buf.getvalue()))
    p.close(fig)
    return blobs


def write_figure_files(stem, blobs) -> list:
    """Write each (extension, bytes) of figure_bytes to stem + extension atomically (models.common.atomic_write: a
    temporary file beside it, then renamed; an interrupted or failed write leaves the previous file or none, never a
    truncated one); returns the paths. An OSError names the file asked for, not the temporary one."""
    from kinecal.models.common import atomic_write

    paths = []
    for ext, data in blobs:
        path = stem + ext
        try:
            atomic_write(path, lambda f, data=data: f.write(data), mode="wb")
        except OSError as e:  # (a folder of that name, a full disk)
            raise type(e)(e.errno, e.strerror, path) from None
        paths.append(path)
    return paths


def save(fig, stem, pdf=True):
    """Write stem.png and (pdf) stem.pdf, each atomically (write_figure_files); returns the paths written."""
    return write_figure_files(stem, figure_bytes(fig, ("png", "pdf") if pdf else ("png",)))


class FigureError(RuntimeError):
    """A figure could not be drawn or written; the message names the file and the underlying error."""


def figure_error(stem, e) -> FigureError:
    """The one message of a residual figure that could not be drawn or written, wherever that happened."""
    return FigureError(f"the residual figure {stem}.png could not be written: {type(e).__name__}: {e}")


def residual_figure_bytes(columns, title, stem, pdf=False) -> list:
    """figure_bytes of residual_plot(columns, title): PNG (and PDF with pdf). A failure is figure_error(stem)."""
    try:
        return figure_bytes(residual_plot(columns, title), ("png", "pdf") if pdf else ("png",))
    except Exception as e:
        raise figure_error(stem, e) from e


def write_residual_figure(stem, blobs) -> list:
    """write_figure_files(stem, blobs), a failure as figure_error(stem)."""
    try:
        return write_figure_files(stem, blobs)
    except Exception as e:
        raise figure_error(stem, e) from e


def render_residual_figure(columns, title, stem, pdf=False):
    """residual_plot(columns, title) written to stem.png (and stem.pdf with pdf); returns the paths written. Any
    failure is a FigureError naming stem.png and the error's type and text: the same message whether the figure is
    drawn in the calibrate job's process or in its figure worker (studies/figure_worker.py: it draws the bytes, the
    job writes them)."""
    return write_residual_figure(stem, residual_figure_bytes(columns, title, stem, pdf))


DENSITY_ABOVE = 4000  # rows: above this the residual figure shows each series as a 2-D histogram, not markers
DENSITY_BINS = (200, 100)  # (row bins, error bins)


def _row_edges(sets, n_bins):
    """About n_bins row-bin edges over rows 0..n-1 (edges at half rows) with an edge at every change of `sets`
    (the train/held-out split): each run of one set gets max(1, round(len / width)) equal bins, width = n / n_bins,
    so no bin holds rows of both sets."""
    n = len(sets)
    cuts = [0] + [int(i) for i in np.flatnonzero(sets[1:] != sets[:-1]) + 1] + [n]
    width = n / n_bins
    edges = [np.linspace(lo - 0.5, hi - 0.5, max(1, round((hi - lo) / width)) + 1) for lo, hi in zip(cuts, cuts[1:])]
    return np.concatenate([edges[0]] + [e[1:] for e in edges[1:]])


def _density(ax, x, v, edges_x, edges_y, color, label):
    """Series v over rows x as a 2-D histogram over the given edges: cells shaded in `color` by their count (log
    scale: a single row still shows), empty cells blank; a legend entry for it."""
    from matplotlib.colors import LinearSegmentedColormap, LogNorm, to_rgb

    ok = np.isfinite(v) & (v >= edges_y[0]) & (v <= edges_y[-1])
    H, _, _ = np.histogram2d(x[ok], v[ok], [edges_x, edges_y])
    if not H.any():
        return
    rgb = to_rgb(color)
    cmap = LinearSegmentedColormap.from_list("density", [(*rgb, 0.25), (*rgb, 1.0)])
    ax.pcolormesh(edges_x, edges_y, np.ma.masked_equal(H.T, 0), cmap=cmap, norm=LogNorm(1, max(H.max(), 2)),
                  shading="flat", rasterized=True)
    ax.plot([], [], "s", color=color, label=label)


def residual_plot(df, title):
    """Per-row position (and rotation) errors, frames only vs calibrated, training and held-out rows (a figure).
    `df`: the residuals table (a DataFrame or a mapping of its columns to arrays). Above DENSITY_ABOVE rows each
    series is a 2-D histogram over (row, error) instead of one marker per row (tens of thousands of markers cost
    seconds to lay out and draw, and hide each other anyway); the axis label says so."""
    p = plt()

    def col(c):
        return np.asarray(df[c])

    n = len(col("pos_mm_calibrated"))
    has_rot = bool((~np.isnan(col("rot_deg_calibrated").astype(float))).any())
    holdout = col("set") == "holdout"
    dense = n > DENSITY_ABOVE
    fig, axes = p.subplots(1, 2 if has_rot else 1, figsize=(9 if has_rot else 5.5, 3.4), squeeze=False)
    for ax, (q, unit) in zip(axes[0], [("pos", "mm"), ("rot", "deg")][: 2 if has_rot else 1]):
        x = np.arange(n)
        series = [(col(f"{q}_{unit}_frames_only").astype(float), "frames only", "o", "#999999"),
                  (col(f"{q}_{unit}_calibrated").astype(float), "calibrated", "s", "#1f77b4")]
        v = np.column_stack([s[0] for s in series]).ravel()
        v = v[np.isfinite(v) & (v > 0)]
        log = len(v) > 1 and v.max() > 30 * v.min()  # errors that span decades: a log axis shows both
        for vals, label, m, color in series:
            if dense and len(v):
                top = v.max() * (1 + 1e-9)
                ey = np.geomspace(v.min(), top, DENSITY_BINS[1] + 1) if log else np.linspace(0, top, DENSITY_BINS[1] + 1)
                _density(ax, x, vals, _row_edges(holdout, DENSITY_BINS[0]), ey, color, label)
            else:  # markers, not bars: a few hundred rows stay readable and cheap to draw
                ax.plot(x, vals, m, ms=3.5, label=label, color=color)
        if log:
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
        if holdout.any():
            ax.axvline(np.flatnonzero(holdout)[0] - 0.5, color="k", lw=0.8, ls="--")
        ax.set_xlabel("measurement row" + (" (training | held-out)" if holdout.any() else "")
                      + (f"\n{n} rows in {DENSITY_BINS[0]} x {DENSITY_BINS[1]} bins, shade: row count (log)"
                         if dense else ""))
        ax.set_ylabel(f"{'position' if q == 'pos' else 'rotation'} error [{unit}]"
                      + (" (log scale)" if ax.get_yscale() == "log" else ""))
        # loc="best" tests every histogram cell for overlap (seconds): a fixed corner, see-through
        ax.legend(**({"loc": "upper right", "framealpha": 0.6} if dense else {}))
    fig.suptitle(title)
    return fig


def png_base64(fig, dpi: int = 100, tight: bool = True) -> str:
    """The figure as base64 PNG text (for self-contained HTML pages); the figure is closed. tight: lay it out
    with tight_layout first (False: the caller already placed its parts)."""
    import base64
    import io

    import matplotlib.pyplot as p

    buf = io.BytesIO()
    if tight:
        fig.tight_layout()
    fig.savefig(buf, format="png", dpi=dpi)
    p.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")
