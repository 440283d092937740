"""``report.html``: one self-contained page a person reads after a scan (pictures as inline PNG).

The part with its surfaces coloured (two viewpoints), a deviation map of the points against the
model, residual histograms per surface, coverage per view, the table of surfaces with their
uncertainties, the table of relations (given, discovered, rejected and why), and timings.
Pictures by matplotlib (Agg, no screen needed). Part frame, millimetres.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Callable
from concurrent.futures import BrokenExecutor, Executor
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from fitting.primitives import from_fields  # noqa: E402

from .durable import atomic_write  # noqa: E402

__all__ = ["write_report"]

_MAX_POINTS = 40_000


def _png(fig) -> str:
    """The figure as an inline PNG. Figures are laid out by hand (fixed margins): matplotlib's
    constrained layout measures every tick label first, which took half of a report's time."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _sample(n: int) -> np.ndarray:
    return np.linspace(0, n - 1, min(n, _MAX_POINTS)).astype(int)


def _two_views(fig, points, **scatter):
    """The points from two sides (3D axes, mm): one scatter per side, so that its points are
    drawn far to near, and without depth shading, so that a colour is the colour of its value
    or surface. Returns the last scatter (for a colour bar)."""
    for k, (elev, azim) in enumerate([(30, -60), (30, 120)]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        sc = ax.scatter(*points.T, s=0.5, depthshade=False, **scatter)
        ax.view_init(elev, azim)
        ax.set_box_aspect(np.ptp(points, axis=0) + 1e-9)
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
        ax.set_zlabel("z mm")
        ax.zaxis.set_major_locator(MaxNLocator(4))
    fig.subplots_adjust(left=0.02, right=0.86, bottom=0.08, top=0.92, wspace=0.15)
    return sc


def _surfaces_figure(points, labels, ids):
    pick = _sample(len(points))
    cmap = plt.get_cmap("tab20")
    colours = np.asarray([cmap(i % 20) for i in range(len(ids))] + [to_rgba("lightgrey")])
    fig = plt.figure(figsize=(11, 5))
    _two_views(fig, points[pick], c=colours[labels[pick]])        # label -1: the last, grey
    handles = [Line2D([], [], ls="", marker="o", color=colours[i], label=sid)
               for i, sid in enumerate(ids)]
    fig.legend(handles=handles, loc="center right", fontsize=8)
    fig.suptitle("surfaces found (grey: unassigned)")
    return _png(fig)


def _deviation_figure(points, deviation):
    pick = _sample(len(points))
    fig = plt.figure(figsize=(11, 5))
    lim = max(float(np.percentile(np.abs(deviation), 99)), 1e-6)
    sc = _two_views(fig, points[pick], c=deviation[pick], cmap="coolwarm", vmin=-lim, vmax=lim)
    fig.colorbar(sc, cax=fig.add_axes((0.92, 0.15, 0.012, 0.7)),
                 label="signed distance to its surface, mm")
    fig.suptitle("deviation of the points from the fitted model")
    return _png(fig)


def _histograms(deviation, labels, ids):
    cols = min(4, max(len(ids), 1))
    rows = int(np.ceil(len(ids) / cols)) or 1
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.3 * rows), squeeze=False)
    height = 2.3 * rows                           # inches; margins for the labels, in inches
    fig.subplots_adjust(left=0.05, right=0.98, bottom=0.5 / height, top=1 - 0.3 / height,
                        wspace=0.25, hspace=0.55)
    for ax in axes.ravel():
        ax.set_visible(False)
    for i, sid in enumerate(ids):
        ax = axes.ravel()[i]
        ax.set_visible(True)
        r = deviation[labels == i]
        ax.stairs(*np.histogram(r, bins=60), fill=True, color="steelblue")
        ax.set_title(f"{sid}: rms {np.sqrt(np.mean(r ** 2)):.3f} mm", fontsize=9)
        ax.set_xlabel("mm", fontsize=8)
    return _png(fig)


def _coverage_figure(view_index, labels, ids, angles):
    views = sorted(set(int(v) for v in view_index))
    counts = np.array([[np.sum((view_index == v) & (labels == i)) for v in views] for i in range(len(ids))])
    fig, ax = plt.subplots(figsize=(11, 3.5))
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.15, top=0.91)
    bottom = np.zeros(len(views))
    cmap = plt.get_cmap("tab20")
    for i, sid in enumerate(ids):
        ax.bar(range(len(views)), counts[i], bottom=bottom, color=cmap(i % 20), label=sid)
        bottom += counts[i]
    ax.set_xticks(range(len(views)))
    ax.set_xticklabels([f"{v}\n{angles.get(v, 0):.0f}°" for v in views], fontsize=7)
    ax.set_ylabel("points kept in the merged cloud")
    ax.set_title("coverage per view (which view contributed the points of each surface)")
    ax.legend(fontsize=7, ncol=8)
    return _png(fig)


def _table(headers, rows) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _error_model(error_model: dict | None) -> str:
    """A paragraph on what the standard deviations stand for."""
    if not error_model:
        return ""
    text = ("Every standard deviation is the total of two parts: statistical (" +
            error_model["statistical"] + ") and systematic (what no number of points averages "
            "away). ")
    if error_model["statistical_only"]:
        text += "Here: " + error_model["note"] + "."
    else:
        sys = error_model["systematic"]
        text += "Here the systematic part comes from " + sys["source"] + ": " + "; ".join(
            f"{k} {_fmt(v)}" for k, v in sys.items() if k != "source" and v) + "."
    return f"<p>{html.escape(text)}</p>"


def _measured(test: dict) -> str:
    """How far the data put a discovered relation from holding, with its σ's parts."""
    for unit, key in (("°", "angle_deg"), (" mm", "mm")):
        std = test.get(f"std_{key}")
        if std:
            return (f"{test[f'deviation_{key}']:.3g}{unit} (σ {std['total']:.2g} / "
                    f"{std['statistical']:.2g} / {std['systematic']:.2g})")
    return ""


def _drawn(helper: Executor | None, figure, *args) -> Callable[[], str]:
    """``figure(*args)``'s PNG, drawn by ``helper`` (a process of its own) while this one draws
    others, or here: without a helper, or with one that broke (its process killed: the report
    is still written)."""
    try:
        future = None if helper is None else helper.submit(figure, *args)
    except BrokenExecutor:
        future = None
    if future is None:
        png = figure(*args)
        return lambda: png

    def result() -> str:
        try:
            return future.result()
        except BrokenExecutor:
            return figure(*args)
    return result


def write_report(path: str | Path, model: dict, points: np.ndarray, labels: np.ndarray,
                 view_index: np.ndarray | None, angles: dict[int, float], summary: dict,
                 helper: Executor | None = None) -> Path:
    """Write the report for a model (model.json dict) and its labelled cloud: a scan's merged
    cloud, with the view of each point (``view_index``) and the views' table angles, or a
    fitted cloud from elsewhere (``view_index`` None: no coverage section). ``helper``: a
    process (:func:`acquisition.figure_process.figure_process`) that draws the deviation map
    and the histograms while this one draws the other two figures (the same pictures, in about
    half the time on two cores)."""
    ids = [s["id"] for s in model["surfaces"]]
    deviation = np.zeros(len(points))
    for i, s in enumerate(model["surfaces"]):
        sel = labels == i
        deviation[sel] = from_fields(s).distances(points[sel])
    deviation_map = _drawn(helper, _deviation_figure, points, deviation)
    histograms = _drawn(helper, _histograms, deviation, labels, ids)
    surfaces = _surfaces_figure(points, labels, ids)
    coverage = None if view_index is None else _coverage_figure(view_index, labels, ids, angles)
    surface_rows = []
    for s in model["surfaces"]:
        params = {k: v for k, v in s.items() if k not in ("id", "type", "points", "inliers", "rms",
                                                          "kappa2") and not k.startswith("std")}
        parts = [s.get(k, {}).get("location_mm") for k in ("std", "std_statistical", "std_systematic")]
        surface_rows.append([s["id"], s["type"], s["points"], f"{s['rms']:.3f}",
                             "; ".join(f"{k} {_fmt(v)}" for k, v in params.items()),
                             " / ".join("–" if v is None else f"{v:.4f}" for v in parts),
                             "; ".join(f"{k} {_fmt(v)}" for k, v in s["std"].items())])
    relation_rows = []
    for c in model["constraints"]:
        value = c.get("value", c.get("value_deg"))
        unit = " mm" if "value" in c else (" °" if "value_deg" in c else "")
        test = c.get("test") or {}
        relation_rows.append([c["type"], ", ".join(c["surfaces"]),
                              "" if value is None else f"{value:g}{unit}", c["source"],
                              f"{c['residual']:.1e}",
                              f"χ² {test['chi2']:.2f} / {test['dof']}" if test else "",
                              _measured(test), "" if not test else
                              ("yes" if test.get("resolved", True) else "no: consistent with both"),
                              c.get("note", "")])
    rejected = [d for d in model.get("discovery", []) if not d["accepted"]
                and not d["reason"].startswith("implied")]
    rejected.sort(key=lambda d: d.get("deviation", np.inf))
    rejected_rows = [[d["type"], ", ".join(d["surfaces"]),
                      _fmt(d.get("value", d.get("value_deg", ""))), d["reason"]] for d in rejected[:60]]
    timing_rows = [[k, f"{v:.2f} s"] for k, v in summary.get("seconds", {}).items()]
    summary_rows = [[k, _fmt(v)] for k, v in summary.items() if k != "seconds"]
    sections = [
        "<h1>scan2model report</h1>",
        _table(["", ""], summary_rows),
        "<h2>Surfaces</h2>", f'<img alt="surfaces" src="{surfaces}">',
        "<h2>Error model</h2>", _error_model(model.get("error_model")),
        _table(["id", "type", "points", "rms mm", "parameters (part frame, mm / deg)",
                "position std mm: total / statistical / systematic", "standard deviations (total)"],
               surface_rows),
        "<h2>Deviation from the model</h2>",
        f'<img alt="deviation map" src="{deviation_map()}">',
        f'<img alt="residual histograms" src="{histograms()}">',
        "<h2>Relations enforced</h2>",
        _table(["type", "surfaces", "value", "source", "residual", "test",
                "measured off by (σ total / statistical / systematic)", "resolved", "note"],
               relation_rows),
        f"<h2>Candidates rejected ({len(rejected)}; the closest {len(rejected_rows)} shown)</h2>",
        _table(["type", "surfaces", "value", "why not"], rejected_rows),
    ]
    if coverage is not None:
        sections += ["<h2>Coverage</h2>", f'<img alt="coverage per view" src="{coverage}">']
    sections += ["<h2>Timings</h2>", _table(["stage", "time"], timing_rows)]
    style = ("body{font-family:sans-serif;margin:2em;max-width:1200px}table{border-collapse:collapse;"
             "margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 6px;text-align:left}"
             "th{background:#eee}img{max-width:100%}")
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>scan2model report</title>"
            f"<style>{style}</style></head><body>{''.join(sections)}</body></html>")
    path = Path(path)
    atomic_write(path, page.encode("utf-8"))
    return path
