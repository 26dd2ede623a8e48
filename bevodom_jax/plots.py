"""Evaluation figures (matplotlib, Agg backend, host only): trajectories and scale drift."""

from __future__ import annotations

import os
import tempfile
from typing import Any, Mapping

import numpy as np


def _new_figure(figsize: tuple[float, float]):
  # A bare Figure on the Agg canvas: no pyplot, no global backend switch, no display.
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  fig = Figure(figsize=figsize)
  FigureCanvasAgg(fig)
  return fig, fig.add_subplot(1, 1, 1)


def _save_atomic(fig, path: str | os.PathLike) -> None:
  path = os.fspath(path)
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".", suffix=".png")
  os.close(fd)
  try:
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _as_xy(xy: Any, what: str) -> np.ndarray:
  xy = np.asarray(xy, dtype=np.float64)
  if xy.ndim != 2 or xy.shape[1] != 2:
    raise ValueError(f"{what}: expected f64[N, 2] ground-plane positions, got {xy.shape}")
  return xy


def plot_trajectories(path_png: str | os.PathLike, estimates: Mapping[str, Any], gt_xy: Any,
                      title: str = "") -> None:
  """Ground-plane trajectories, estimates against GT (equal aspect, start marked).

  Args:
    path_png: output file.
    estimates: {name: f64[N, 2]} positions (ego x forward, y left: plotted as x right, y up).
    gt_xy: f64[N, 2] GT positions.
  """
  gt_xy = _as_xy(gt_xy, "gt_xy")
  fig, ax = _new_figure((6.4, 6.4))
  ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="black", lw=2.0, label="ground truth")
  for name, xy in estimates.items():
    xy = _as_xy(xy, name)
    ax.plot(xy[:, 0], xy[:, 1], lw=1.3, label=name)
  ax.plot(gt_xy[0, 0], gt_xy[0, 1], marker="o", color="red", ms=8, ls="none", label="start")
  ax.set_aspect("equal", adjustable="datalim")
  ax.set_xlabel("x [m]")
  ax.set_ylabel("y [m]")
  ax.grid(True, alpha=0.3)
  ax.legend(loc="best", fontsize=8)
  if title:
    ax.set_title(title)
  _save_atomic(fig, path_png)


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
  ax.set_xlabel("GT path distance [m]")
  ax.set_ylabel("log2 scale factor")
  ax.grid(True, alpha=0.3)
  ax.legend(loc="best", fontsize=8)
  if title:
    ax.set_title(title)
  _save_atomic(fig, path_png)
