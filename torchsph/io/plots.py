"""Line plots of run diagnostics with matplotlib (labelled axes with units, a legend per panel)."""

from __future__ import annotations

from pathlib import Path


def time_series(panels, path, title: str | None = None, dpi: int = 120) -> Path:
    """Write side-by-side panels of curves over time as a PNG.

    Args:
        panels: a list of ``(y_label, {series_label: (t, y)})``: each panel's y-axis label
            (with its unit) and its curves, ``t`` in s.
        path: the PNG file to write.
        title: an optional figure title.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.8 * len(panels), 3.6), squeeze=False)
    for ax, (ylabel, series) in zip(axes[0], panels):
        for label, (t, y) in series.items():
            ax.plot(t, y, label=label, linewidth=1.6)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
