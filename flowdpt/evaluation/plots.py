"""PNG plots of normalised IQM curves: vs episode (online, in-context improvement) and vs prompt size (offline).
Drawn on a bare ``Figure`` with an Agg canvas, no pyplot: matplotlib's global backend is never changed and no
window opens, which matters inside a notebook or an application with its own backend."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Union

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator, NullLocator

from .scores import Aggregate, IQMResult, ScoreError

__all__ = ["plot_online", "plot_offline"]

# One curve: x -> IQMResult (or its to_dict() form, e.g. read back from results.json), or a whole Aggregate.
Curve = Union[Mapping[Any, Union[IQMResult, Mapping[str, Any]]], Aggregate]


def _default_ylabel(curves: Mapping[str, Curve]) -> str:
    """Name the CI level when the curves carry it (Aggregate.ci); a bare IQMResult does not, 95 % is the default."""
    levels = {c.ci for c in curves.values() if isinstance(c, Aggregate)}
    level = levels.pop() if len(levels) == 1 else 0.95
    return f"Normalized score IQM ({level * 100:g}% CI)"


def _points(label: str, curve: Curve) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sorted x, iqm, low, high arrays of one curve."""
    if isinstance(curve, Aggregate):
        curve = curve.curve
    if not isinstance(curve, Mapping) or not curve:
        raise ScoreError(f"curve {label!r} has no points (expected a non-empty mapping x -> IQMResult)")
    rows = []
    for x, r in curve.items():
        if not isinstance(r, IQMResult):
            try:
                r = IQMResult.from_dict(r)
            except (KeyError, TypeError, ValueError) as exc:
                raise ScoreError(f"curve {label!r} at x={x!r}: expected an IQMResult or its dict, got {r!r}") from exc
        try:
            xf = float(x)
        except (TypeError, ValueError) as exc:
            raise ScoreError(f"curve {label!r}: x value {x!r} is not a number") from exc
        rows.append((xf, r.iqm, r.low, r.high))
    return tuple(np.array(sorted(rows), dtype=float).T)


def _draw(curves: Mapping[str, Curve], path: str | Path, *, title: str | None, xlabel: str, ylabel: str | None,
          log2_x: bool, dpi: int, figsize: tuple[float, float]) -> Path:
    if not isinstance(curves, Mapping) or not curves:
        raise ScoreError("nothing to plot: curves must be a non-empty mapping label -> {x: IQMResult}")
    data = {str(label): _points(str(label), c) for label, c in curves.items()}
    if log2_x:
        bad = sorted({x for xs, *_ in data.values() for x in xs if x <= 0})
        if bad:
            raise ScoreError(f"prompt sizes must be positive for a log2 axis, got {bad}")

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)                                         # attaches itself to fig; no global backend
    ax = fig.add_subplot()

    for label, (xs, mid, low, high) in data.items():
        (line,) = ax.plot(xs, mid, marker="o", markersize=4, linewidth=1.8, label=label)
        ax.fill_between(xs, low, high, color=line.get_color(), alpha=0.2, linewidth=0)

    # Reference levels of the normalisation: 1 = demonstrator, 0 = random policy.
    for level, name, shade in ((1.0, "demonstrator", "0.25"), (0.0, "random", "0.55")):
        ax.axhline(level, linestyle="--", linewidth=1.0, color=shade, zorder=0)
        ax.text(0.99, level, f"{name} ", transform=ax.get_yaxis_transform(), color=shade,
                fontsize=8, va="bottom", ha="right")  # right end: the legend goes top-left or bottom

    all_x = np.unique(np.concatenate([xs for xs, *_ in data.values()]))
    if log2_x:
        ax.set_xscale("log", base=2)
        if all_x.size <= 12:                                     # label the prompt sizes actually evaluated
            ax.set_xticks(all_x, labels=[f"{x:g}" for x in all_x])
            ax.xaxis.set_minor_locator(NullLocator())
        if all_x.size == 1:                                      # a single size: give the axis some width
            ax.set_xlim(all_x[0] / 1.5, all_x[0] * 1.5)
    else:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel if ylabel is not None else _default_ylabel(curves))
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9, frameon=True)

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi)
    return out


def plot_online(curves: Mapping[str, Curve], path: str | Path, title: str | None = "Online evaluation", *,
                xlabel: str = "Episode", ylabel: str | None = None, dpi: int = 120,
                figsize: tuple[float, float] = (6.4, 4.2)) -> Path:
    """Normalised IQM vs episode with its CI band, one line per label; writes a PNG and returns its path.
    ``curves``: ``{label: {episode: IQMResult}}`` (or an ``Aggregate``, or a results.json's curve dicts)."""
    return _draw(curves, path, title=title, xlabel=xlabel, ylabel=ylabel, log2_x=False, dpi=dpi, figsize=figsize)


def plot_offline(curves: Mapping[str, Curve], path: str | Path, title: str | None = "Offline (prompted) evaluation",
                 *, xlabel: str = "Prompt size (transitions)", ylabel: str | None = None, dpi: int = 120,
                 figsize: tuple[float, float] = (6.4, 4.2)) -> Path:
    """Normalised IQM vs prompt size (keys of ``curves``, as :func:`plot_online`) on a log2 axis; writes a PNG."""
    return _draw(curves, path, title=title, xlabel=xlabel, ylabel=ylabel, log2_x=True, dpi=dpi, figsize=figsize)
