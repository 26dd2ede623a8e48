"""Evaluation figures (matplotlib, Agg backend, host only): trajectories, scale drift, learning
curves."""

from __future__ import annotations

import os
from typing import Any, Mapping

import numpy as np
from matplotlib import ticker
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from bevodom_jax import io_utils


def _new_figure(figsize: tuple[float, float], columns: int = 1):
  """(figure, its axes): one axes, or a row of `columns` axes.

  A bare Figure on the Agg canvas: no pyplot, no global backend switch, no display.
  """
  fig = Figure(figsize=figsize)
  FigureCanvasAgg(fig)
  return fig, fig.add_subplot(1, 1, 1) if columns == 1 else fig.subplots(1, columns)


def _save_atomic(fig, path: str | os.PathLike) -> None:
  with io_utils.atomic_path(path, suffix=".png") as tmp:
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")


def _finish(fig, ax, path: str | os.PathLike, xlabel: str, ylabel: str, title: str) -> None:
  """Labels, grid, legend and title of a one-axes figure; saves it to `path`."""
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.grid(True, alpha=0.3)
  ax.legend(loc="best", fontsize=8)
  if title:
    ax.set_title(title)
  _save_atomic(fig, path)


def _as_xy(xy: Any, what: str) -> np.ndarray:
  xy = np.asarray(xy, dtype=np.float64)
  if xy.ndim != 2 or xy.shape[1] != 2:
    raise ValueError(f"{what}: expected f64[N, 2] ground-plane positions, got {xy.shape}")
  return xy


def plot_trajectories(path_png: str | os.PathLike, estimates: Mapping[str, Any],
                      gt_xy: Any = None, title: str = "") -> None:
  """Ground-plane trajectories, estimates against GT (equal aspect, start marked).

  Args:
    path_png: output file.
    estimates: {name: f64[N, 2]} positions (ego x forward, y left: plotted as x right, y up).
    gt_xy: f64[N, 2] GT positions, or None (no GT: the start is the first estimate's).
  """
  fig, ax = _new_figure((6.4, 6.4))
  start = None
  if gt_xy is not None:
    gt_xy = _as_xy(gt_xy, "gt_xy")
    ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="black", lw=2.0, label="ground truth")
    start = gt_xy[0]
  for name, xy in estimates.items():
    xy = _as_xy(xy, name)
    ax.plot(xy[:, 0], xy[:, 1], lw=1.3, label=name)
    start = xy[0] if start is None else start
  if start is not None:
    ax.plot(start[0], start[1], marker="o", color="red", ms=8, ls="none", label="start")
  ax.set_aspect("equal", adjustable="datalim")
  _finish(fig, ax, path_png, "x [m]", "y [m]", title)


def plot_scale_drift(path_png: str | os.PathLike, series: Mapping[str, tuple[Any, Any]],
                     title: str = "") -> None:
  """Signed log2 scale factor log2(d / d^GT) per segment along the GT path (paper Fig. 5).

  Args:
    path_png: output file.
    series: {name: (path_positions f64[S] metres, log2_factors f64[S])}, e.g. the
      `segment_path_m` and `segment_log2` of `metrics.scale_drift`.
  """
  fig, ax = _new_figure((8.0, 3.6))
  ax.axhline(0.0, color="black", lw=1.0)
  for name, (pos, val) in series.items():
    pos = np.asarray(pos, dtype=np.float64).reshape(-1)
    val = np.asarray(val, dtype=np.float64).reshape(-1)
    if pos.shape != val.shape:
      raise ValueError(f"{name}: {pos.shape[0]} positions for {val.shape[0]} scale factors")
    mean_abs = float(np.mean(np.abs(val))) if val.size else float("nan")
    ax.plot(pos, val, lw=1.2, label=f"{name} (D = {mean_abs:.4f})")
  _finish(fig, ax, path_png, "GT path distance [m]", "log2 scale factor", title)


def plot_learning_curves(path: str | os.PathLike, series: Mapping[str, list[dict]]) -> None:
  """Held-out per-pair translation error and |log2 scale error| against training minutes.

  `series`: variant -> rows with "minutes", "trans_err_m", "log2_scale_err" and the mean-motion
  predictor's "mean_motion/trans_err_m", "mean_motion/log2_scale_err" (drawn dashed, black).
  Log y axes (the first evaluations can be 10-20 x the last); past 10 variants the colours
  repeat with another line style; the legend sits right of the axes.
  """
  fig, axes = _new_figure((11, 4.2), columns=2)
  styles = ("-", "--", "-.", ":")
  for ax, key, title in ((axes[0], "trans_err_m", "per-pair translation error (m)"),
                         (axes[1], "log2_scale_err", "per-pair |log2 scale error|")):
    for index, (name, rows) in enumerate(series.items()):
      ax.plot([r["minutes"] for r in rows], [r[key] for r in rows], marker="o", ms=3,
              color=f"C{index % 10}", ls=styles[(index // 10) % len(styles)], label=name)
      if index == 0 and rows:
        ax.axhline(rows[0][f"mean_motion/{key}"], color="k", ls=(0, (4, 2)), lw=1.5,
                   label="mean-motion predictor")
    ax.set_xlabel("training minutes")
    ax.set_title(title)
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    ax.grid(alpha=0.3, which="both")
  handles, labels = axes[0].get_legend_handles_labels()
  fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8)
  fig.tight_layout()
  _save_atomic(fig, path)
