"""The comparison report's PNG plots (matplotlib, imported lazily)."""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_cycles", "plot_file", "save_png"]


_COLORS = {"reference": "#1f77b4", "reference-tp": "#17becf", "qp-weighted": "#bcbd22",
           "qp-strict": "#2ca02c", "qp-hard": "#d62728", "pink": "#9467bd", "mink": "#ff7f0e"}


def _color(solver: str, i: int) -> str | tuple[float, float, float, float]:
    import matplotlib

    if solver in _COLORS:
        return _COLORS[solver]
    rgba: tuple[float, float, float, float] = matplotlib.colormaps["tab10"](i % 10)
    return rgba


def plot_file(stem: str, logs: dict[str, dict[str, Any]], robot_limits: tuple[Any, Any] | None,
               folder: Path, dpi: int) -> list[str]:
    """Task error and clearance over time, and joint trajectories, of run 0."""
    import matplotlib.pyplot as plt

    written = []
    have_ori = any(np.isfinite(np.asarray(lg["orientation_error"], dtype=float)).any()
                   for lg in logs.values())
    have_clear = any(np.isfinite(np.asarray(lg["clearance"], dtype=float)).any()
                     for lg in logs.values())
    panels = 1 + int(have_ori) + int(have_clear)
    fig, axes = plt.subplots(panels, 1, figsize=(7.5, 1.9 * panels + 0.6), sharex=True,
                             squeeze=False)
    ax_list = list(axes[:, 0])
    for i, (solver, lg) in enumerate(logs.items()):
        t = np.asarray(lg["t"], dtype=float)
        kw = {"color": _color(solver, i), "lw": 1.0, "label": solver}
        ax_list[0].semilogy(t, np.maximum(np.asarray(lg["position_error"], dtype=float), 1e-7),
                            **kw)
        k = 1
        if have_ori:
            ax_list[k].semilogy(t, np.maximum(np.asarray(lg["orientation_error"], dtype=float),
                                              1e-7), **kw)
            k += 1
        if have_clear:
            ax_list[k].plot(t, 1e3 * np.asarray(lg["clearance"], dtype=float), **kw)
    ax_list[0].set_ylabel("position error [m]")
    k = 1
    if have_ori:
        ax_list[k].set_ylabel("orientation error [rad]")
        k += 1
    if have_clear:
        ax_list[k].axhline(0.0, color="k", lw=0.8)
        ax_list[k].set_ylabel("clearance [mm]")
        # the interesting part is near the obstacles: cap at twice the start clearance
        starts = [float(lg["clearance"][0]) for lg in logs.values()
                  if len(lg["clearance"]) and lg["clearance"][0] is not None
                  and math.isfinite(float(lg["clearance"][0]))]
        lows = [float(np.nanmin(np.asarray(lg["clearance"], dtype=float)))
                for lg in logs.values()
                if np.isfinite(np.asarray(lg["clearance"], dtype=float)).any()]
        if starts and lows:
            ax_list[k].set_ylim(min(0.0, 1.1e3 * min(lows)) - 5.0, 2e3 * max(starts))
    ax_list[-1].set_xlabel("t [s]")
    ax_list[0].legend(fontsize=7, ncol=4, loc="upper right")
    ax_list[0].set_title(f"{stem}: task error and clearance (nominal run)", fontsize=9)
    for ax in ax_list:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    name = f"{stem}_errors.png"
    save_png(fig, folder / name, dpi)
    written.append(name)
    # joints, normalised to their limits (0 = lower, 1 = upper)
    n = len(logs)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(1.9 * cols + 0.6, 1.6 * rows + 0.5),
                             sharex=True, sharey=True, squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (solver, lg) in zip(axes.flat, logs.items(), strict=False):
        t = np.asarray(lg["t"], dtype=float)
        q = np.asarray(lg["q"], dtype=float)
        if robot_limits is not None:
            lo, hi = (np.asarray(a, dtype=float) for a in robot_limits)
            span = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)
            q = (q - np.where(np.isfinite(lo), lo, 0.0)) / span
            ax.axhline(0.0, color="k", lw=0.6)
            ax.axhline(1.0, color="k", lw=0.6)
        ax.plot(t, q, lw=0.8)
        ax.set_title(solver, fontsize=8)
        ax.tick_params(labelsize=6)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{stem}: joints (0 = lower limit, 1 = upper limit), nominal run", fontsize=9)
    fig.supxlabel("t [s]", fontsize=8)
    fig.tight_layout()
    name = f"{stem}_joints.png"
    save_png(fig, folder / name, dpi)
    written.append(name)
    return written


def save_png(fig: Any, path: Path, dpi: int) -> None:
    """Save a figure as a small PNG (palette-quantised when Pillow is there)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    try:
        from PIL import Image

        buf.seek(0)
        with Image.open(buf) as img:
            img.convert("RGB").quantize(colors=96).save(path, optimize=True)
    except ImportError:
        path.write_bytes(buf.getvalue())


def plot_cycles(per_file: dict[str, dict[str, list[float]]], folder: Path, dpi: int) -> str:
    import matplotlib.pyplot as plt

    n = len(per_file)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    height = max(len(v) for v in per_file.values())
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, rows * (0.28 * height + 0.9)),
                             squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (stem, data) in zip(axes.flat, per_file.items(), strict=False):
        labels = list(data)
        ax.boxplot([np.asarray(data[k], dtype=float) for k in labels], orientation="horizontal",
                   whis=(1, 99), showfliers=False, widths=0.6)
        ax.set_yticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_xscale("log")
        ax.set_title(f"{stem}: cycle time [µs]", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(alpha=0.3, axis="x", which="both")
    fig.suptitle("cycle time per solver, nominal runs (box 25–75 %, whiskers 1–99 %)",
                 fontsize=9)
    fig.tight_layout()
    name = "cycle_times.png"
    save_png(fig, folder / name, dpi)
    return name

