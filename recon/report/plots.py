"""Pictures of a resolution sweep (matplotlib, Agg backend: no display needed).

Each function takes the sweep's run dicts (see :mod:`recon.jobs.sweep`) and a
PNG path, writes the figure atomically, and returns the path.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from recon.io._atomic import atomic_write_bytes

METRIC_STYLE = {"mean": ("o-", "mean"), "p99": ("s-", "99th percentile"), "hausdorff": ("^-", "Hausdorff")}


def _figure(**kw):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure  # a Figure without pyplot: no global state, no GUI

    return Figure(**kw)


def _save(fig, path: str | os.PathLike) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def _ok(runs: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    return [r for r in runs if r.get("status") == "ok"]


def plot_error_convergence(runs: Sequence[Mapping[str, Any]], path: str | os.PathLike, *, metric: str = "mean") -> Path:
    """Relative error against voxel size on log-log axes, with a slope-2 reference line.

    The reference line passes through the ``metric`` error of the coarsest run, so a
    run on it converges quadratically; one above it converges more slowly.
    """
    fig = _figure(figsize=(6.4, 4.8))
    ax = fig.add_subplot()
    ok = [r for r in _ok(runs) if r.get("voxel_size")]
    h = np.array([r["voxel_size"] for r in ok], dtype=np.float64)
    for m, (style, label) in METRIC_STYLE.items():
        e = np.array([np.nan if r["error"].get(f"{m}_rel") is None else r["error"][f"{m}_rel"] for r in ok])
        good = np.isfinite(e) & (e > 0)
        if good.any():
            ax.plot(h[good], e[good], style, label=label, lw=2.0 if m == metric else 1.0)
    if len(ok) >= 1:
        e0 = ok[0]["error"].get(f"{metric}_rel")
        if e0:
            hh = np.array([h.min(), h.max()]) if len(h) > 1 else np.array([h[0] / 2, h[0]])
            ax.plot(hh, e0 * (hh / h[0]) ** 2, "k--", lw=1, label="slope 2 (error ∝ h²)")
    for r in ok:
        if r.get("order") is not None:
            ax.annotate(
                f"{r['resolution']}: order {r['order']:.2f}",
                (r["voxel_size"], r["error"][f"{metric}_rel"]),
                textcoords="offset points", xytext=(6, -10), fontsize=8,
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("voxel size (world units)")
    primary = ok[0]["error"].get("primary", "") if ok else ""
    ax.set_ylabel(f"error / bounding-box diagonal ({primary})")
    ax.set_title("Error against voxel size")
    ax.grid(True, which="both", alpha=0.3)
    if ok:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_cost(runs: Sequence[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Time per stage (stacked) and peak / predicted memory against resolution, log-log."""
    fig = _figure(figsize=(11, 4.4))
    ax_t, ax_m = fig.subplots(1, 2)
    ok = _ok(runs)
    res = np.array([r["resolution"] for r in ok], dtype=np.float64)
    stages: list[str] = []
    for r in ok:
        stages += [s for s in r["timings"] if s != "total" and s not in stages]
    bottom = np.zeros(len(ok))
    for s in stages:
        t = np.array([r["timings"].get(s, 0.0) for r in ok])
        ax_t.fill_between(res, bottom, bottom + t, step=None, alpha=0.6, label=s)
        bottom = bottom + t
    ax_t.plot(res, [r["timings"].get("total", np.nan) for r in ok], "k.-", label="total")
    ax_t.set_xscale("log", base=2)
    ax_t.set_xlabel("resolution (cells along the longest side)")
    ax_t.set_ylabel("seconds")
    ax_t.set_title("Time per stage")
    ax_t.grid(True, alpha=0.3)
    if ok:
        ax_t.legend(fontsize=7, loc="upper left")

    all_res = np.array([r["resolution"] for r in runs], dtype=np.float64)
    pred = np.array([np.nan if r.get("predicted_memory_mb") is None else r["predicted_memory_mb"] for r in runs])
    ax_m.plot(all_res, pred, "s--", color="grey", label="predicted (extra)")
    peak = np.array([np.nan if r.get("peak_memory_mb") is None else r["peak_memory_mb"] for r in ok])
    base = np.array([np.nan if r.get("baseline_memory_mb") is None else r["baseline_memory_mb"] for r in ok])
    ax_m.plot(res, peak, "o-", label="peak RSS")
    if np.isfinite(base).any():
        ax_m.plot(res, peak - base, "o:", label="peak - baseline")
    refused = [r for r in runs if r.get("status") == "refused"]
    for r in refused:
        ax_m.annotate("refused", (r["resolution"], r.get("predicted_memory_mb") or 1), fontsize=8, color="red")
    ax_m.set_xscale("log", base=2)
    ax_m.set_yscale("log")
    ax_m.set_xlabel("resolution (cells along the longest side)")
    ax_m.set_ylabel("MiB")
    ax_m.set_title("Memory")
    ax_m.grid(True, which="both", alpha=0.3)
    ax_m.legend(fontsize=8)
    return _save(fig, path)


def panels_side_by_side(panels: Sequence[tuple[str | os.PathLike, str]], path: str | os.PathLike) -> Path:
    """Pictures already rendered (``(png, title)`` pairs, e.g. one mesh render per resolution) in one row, one PNG."""
    import matplotlib.image as mpimg

    fig = _figure(figsize=(3.2 * max(len(panels), 1), 3.4))
    axes = fig.subplots(1, max(len(panels), 1), squeeze=False)[0]
    for ax, (png, title) in zip(axes, panels):
        ax.imshow(mpimg.imread(png))
        ax.set_title(title, fontsize=9)
    for ax in axes:
        ax.axis("off")
    return _save(fig, path)
