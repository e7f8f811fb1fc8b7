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


def save(fig, stem, pdf=True):
    """Write stem.png and (pdf) stem.pdf; returns the paths written."""
    fig.tight_layout()
    paths = [stem + ".png"] + ([stem + ".pdf"] if pdf else [])
    for path in paths:
        fig.savefig(path)
    import matplotlib.pyplot as p

    p.close(fig)
    return paths


def residual_figure(df, stem, title):
    """residual_plot written to stem.png and stem.pdf."""
    return save(residual_plot(df, title), stem)


def residual_plot(df, title):
    """Per-row position (and rotation) errors, frames only vs calibrated, training and held-out rows (a figure)."""
    p = plt()
    has_rot = df["rot_deg_calibrated"].notna().any()
    fig, axes = p.subplots(1, 2 if has_rot else 1, figsize=(9 if has_rot else 5.5, 3.4), squeeze=False)
    for ax, (q, unit) in zip(axes[0], [("pos", "mm"), ("rot", "deg")][: 2 if has_rot else 1]):
        x = np.arange(len(df))
        # markers, not bars: a few hundred rows stay readable and cheap to draw
        ax.plot(x, df[f"{q}_{unit}_frames_only"], "o", ms=3.5, label="frames only", color="#999999")
        ax.plot(x, df[f"{q}_{unit}_calibrated"], "s", ms=3.5, label="calibrated", color="#1f77b4")
        v = df[[f"{q}_{unit}_frames_only", f"{q}_{unit}_calibrated"]].to_numpy(float).ravel()
        v = v[np.isfinite(v) & (v > 0)]
        if len(v) > 1 and v.max() > 30 * v.min():  # errors that span decades: a log axis shows both
            ax.set_yscale("log")
        else:
            ax.set_ylim(bottom=0)
        if (df["set"] == "holdout").any():
            ax.axvline(np.flatnonzero(df["set"] == "holdout")[0] - 0.5, color="k", lw=0.8, ls="--")
        ax.set_xlabel("measurement row" + (" (training | held-out)" if (df["set"] == "holdout").any() else ""))
        ax.set_ylabel(f"{'position' if q == 'pos' else 'rotation'} error [{unit}]"
                      + (" (log scale)" if ax.get_yscale() == "log" else ""))
        ax.legend()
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
