"""Shared report helpers: mean/std band line plots (PNG), markdown tables, and the atomic
writes of both.

Figures are built with ``matplotlib.figure.Figure`` (no pyplot, no global state, no display
needed) and saved as PNG with `save_figure()`; tables and other text with `write_text()`. Both
replace the file atomically, so a report written beside a running study is never seen half-way.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from experiments.runner.files import atomic_write, atomic_write_text

__all__ = [
    "format_mean_std",
    "markdown_table",
    "mean_std",
    "plot_mean_std",
    "save_band_plot",
    "save_figure",
    "stack_curves",
    "write_table",
    "write_text",
]


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Writes a report's text file (UTF-8) atomically; parent directories are created.

    Returns:
        The path written.
    """
    return atomic_write_text(path, text)


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Saves ``fig`` atomically, in the format of ``path``'s suffix (``.png``).

    Returns:
        The path written.
    """
    fmt = Path(path).suffix.lstrip(".") or "png"
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi))


def stack_curves(curves: Sequence[Sequence[float]]) -> np.ndarray:
    """Stacks per-run curves ``[runs][T_i]`` into ``[runs, max T_i]``, padding the shorter ones
    with NaN (a run cut short, or one with fewer iterations)."""
    n = max(len(c) for c in curves)
    return np.array([list(c) + [math.nan] * (n - len(c)) for c in curves], dtype=float)


def mean_std(curves: Any) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation over runs (axis 0).

    Args:
        curves: array-like ``[n_runs, T]`` (or ``[n_runs]``) of equal-length runs.

    Returns:
        ``(mean, std)`` of shape ``[T]`` (or scalars); std is the population std (ddof=0), so a
        single run has std 0. NaNs (e.g. runs that ended early) are ignored.

    Raises:
        ValueError: if ``curves`` is empty or ragged.
    """
    try:
        arr = np.asarray(curves, dtype=float)
    except ValueError as e:
        raise ValueError(f"curves must have equal lengths, got ragged data ({e})") from e
    if arr.ndim == 0 or arr.shape[0] == 0:
        raise ValueError(f"curves must be a non-empty [n_runs, ...] array, got shape {arr.shape}")
    with np.errstate(invalid="ignore"):
        return np.nanmean(arr, axis=0), np.nanstd(arr, axis=0)


def plot_mean_std(
    ax: Axes,
    x: Any,
    curves: Any,
    *,
    label: str | None = None,
    color: str | None = None,
    alpha: float = 0.25,
) -> None:
    """Draws the mean over runs as a line and mean +/- one std as a shaded band.

    Args:
        ax: matplotlib axes.
        x: x values ``[T]``.
        curves: ``[n_runs, T]`` values (see `mean_std()`).
        label: legend label of the line.
        color: line and band color (default: the axes' next color).
        alpha: band opacity in ``[0, 1]``.

    Raises:
        ValueError: if the shapes do not match or ``alpha`` is outside ``[0, 1]``.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    mean, std = mean_std(curves)
    x = np.asarray(x, dtype=float)
    if mean.ndim != 1 or x.shape != mean.shape:
        raise ValueError(f"x has shape {x.shape} but curves have shape [n_runs, {mean.shape}]")
    (line,) = ax.plot(x, mean, label=label, color=color)
    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=alpha, linewidth=0)


def save_band_plot(
    path: str | os.PathLike,
    series: Mapping[str, Any],
    x: Any = None,
    *,
    xlabel: str = "",
    ylabel: str = "",
    title: str | None = None,
    logy: bool = False,
    figsize: tuple[float, float] = (6.0, 4.0),
    dpi: int = 120,
) -> Path:
    """Saves a PNG with one mean/std band line per series.

    Args:
        path: output file (``.png``); parent directories are created.
        series: label -> ``[n_runs, T]`` curves of that method/setting.
        x: shared x values ``[T]``; default ``0 .. T-1`` for each series.
        xlabel: x axis label.
        ylabel: y axis label.
        title: figure title.
        logy: logarithmic y axis (parts of a band at or below zero are not drawn).
        figsize: figure size in inches.
        dpi: resolution.

    Returns:
        The path written.

    Raises:
        ValueError: if ``series`` is empty, or a series is ragged or does not match ``x``.
    """
    if not series:
        raise ValueError("series must hold at least one label -> curves entry")
    fig = Figure(figsize=figsize, layout="constrained")
    ax = fig.add_subplot()
    for label, curves in series.items():
        try:
            mean, _ = mean_std(curves)
            xs = np.arange(mean.shape[0]) if x is None else x
            plot_mean_std(ax, xs, curves, label=label)
        except ValueError as e:
            raise ValueError(f"series {label!r}: {e}") from e
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    return save_figure(fig, path, dpi)


def format_mean_std(values: Sequence[float] | np.ndarray, fmt: str = ".3g") -> str:
    """Formats ``mean ± std`` of some numbers (population std, as `mean_std()`).

    Args:
        values: the numbers (one per run).
        fmt: format spec for both numbers.

    Returns:
        E.g. ``"1.23 ± 0.045"``; ``"n/a"`` for no values.
    """
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return "n/a"
    mean, std = mean_std(arr.reshape(arr.size))
    return f"{format(float(mean), fmt)} ± {format(float(std), fmt)}"


def _cell(value: Any, floatfmt: str) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (float, np.floating)):
        return "nan" if math.isnan(value) else format(float(value), floatfmt)
    return str(value).replace("|", "\\|").replace("\n", " ")


def markdown_table(
    headers: Sequence[str], rows: Sequence[Sequence[Any]], floatfmt: str = ".3g"
) -> str:
    """Formats a GitHub-flavoured markdown table.

    Args:
        headers: column names.
        rows: one sequence of cells per row; floats are formatted with ``floatfmt``, other
            values with ``str`` (``|`` escaped).
        floatfmt: format spec for float cells.

    Returns:
        The table text, ending with a newline.

    Raises:
        ValueError: if a row has a different number of cells than ``headers``.
    """
    head = [_cell(h, floatfmt) for h in headers]
    body = []
    for i, row in enumerate(rows):
        if len(row) != len(head):
            raise ValueError(f"rows[{i}] has {len(row)} cells, headers have {len(head)}")
        body.append([_cell(c, floatfmt) for c in row])
    widths = [max(len(r[j]) for r in [head, *body]) for j in range(len(head))]
    lines = [
        "| " + " | ".join(c.ljust(w) for c, w in zip(head, widths, strict=True)) + " |",
        "|" + "|".join("-" * (w + 2) for w in widths) + "|",
    ]
    lines += [
        "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in body
    ]
    return "\n".join(lines) + "\n"


def write_table(
    path: str | os.PathLike,
    headers: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    title: str | None = None,
    floatfmt: str = ".3g",
) -> str:
    """Writes a markdown table (under an optional ``## title``) to ``path``.

    Args:
        path: output file (``.md``); parent directories are created.
        headers: column names.
        rows: table rows (see `markdown_table()`).
        title: heading written above the table.
        floatfmt: format spec for float cells.

    Returns:
        The text written, so a report can also print it.
    """
    text = markdown_table(headers, rows, floatfmt)
    if title:
        text = f"## {title}\n\n{text}"
    write_text(path, text)
    return text
