"""Recall-vs-distance curves (as in the InLoc paper's figures) as a PNG, with matplotlib's Agg canvas
(no global backend switch, no display needed)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..datasets.imageio import atomic_path
from ..errors import InLocError
from .metrics import EvalReport


def plot_recall_curves(reports: dict[str, EvalReport], out_png: str | Path) -> Path:
    """One panel per group ("all" and each floor), one line per method; atomic write of ``out_png``."""
    if not reports:
        raise InLocError("plot_recall_curves: no reports given")
    groups: list[str] = []
    for r in reports.values():
        groups += [g for g in r.groups if g not in groups]
    fig = Figure(figsize=(4.2 * len(groups), 3.6), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    for ax, g in zip(axes, groups):
        for method, r in reports.items():
            s = r.groups.get(g)
            if s is not None:
                ax.plot(s.curve_m, 100 * s.curve_recall, label=f"{method} (n={s.n})")
        deg = next(iter(reports.values())).curve_deg
        ax.set(
            title=g,
            xlabel="distance threshold [m]",
            ylabel=f"localized within {deg:g}° [%]",
            ylim=(0, 100),
            xlim=(0, None),
        )
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out = Path(out_png)
    with atomic_path(out) as tmp:
        fig.savefig(str(tmp), format="png")
    return out
