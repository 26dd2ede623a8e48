"""`python -m experiments.scale_errors RUN [RUN ...]`: where a run's scale drift comes from.

No model and no JAX: reads what `python -m experiments.kitti` wrote, `<RUN>/eval/<SEQ>.txt` and
`<SEQ>_gt.txt` (KITTI poses, the evaluated frames), and prints per test sequence, for the pairs
of consecutive evaluated frames:

- the signed error of the pair length by GT length (m), straight and turning pairs apart: a
  network that falls back on the training pairs' typical motion makes the slow pairs too long
  and the fast ones too short;
- the autocorrelation of the per-pair log2 scale error at lags 1, 3, 5 and 10 pairs: errors
  that follow the road do not average out over a scale-drift stretch;
- D_scale (paper eq. 5) with one class of pairs replaced by the GT (short, long, turning): how
  much of the drift each class makes;
- with two runs or more, the correlation of the per-pair log2 errors of every run with the
  first's (the same frames): near 1 means the errors are set by the drive and the scene, not by
  the training run, so averaging runs or longer training of the same network buys little.

  python -m experiments.scale_errors runs/cpu-long runs/cpu-long-noflow --sequences 09,10

Pairs whose GT moves less than `--min-motion` (stops) are left out of the error statistics
(the attribution keeps every pair). DESIGN.md, "Learning on CPU", ninth round, has what it
showed on the default world.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from bevodom_jax.eval import metrics
from bevodom_jax.eval import trajectory_io

LENGTH_BINS_M = (0.0, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4, 2.7, 3.0, np.inf)
LAGS = (1, 3, 5, 10)


def pair_log2_errors(gt: np.ndarray, est: np.ndarray, min_motion_m: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(GT length f64[M], estimated length f64[M], log2(est / GT) f64[M], NaN where the GT moves
  less than `min_motion_m`) of the M consecutive pairs."""
  d_gt = np.linalg.norm(metrics.relative_from_absolute(gt)[:, :3, 3], axis=1)
  d_est = np.linalg.norm(metrics.relative_from_absolute(est)[:, :3, 3], axis=1)
  with np.errstate(divide="ignore"):
    log2 = np.where(d_gt >= min_motion_m, np.log2(np.maximum(d_est, 1e-9) / d_gt), np.nan)
  return d_gt, d_est, log2


def bias_by_length(d_gt: np.ndarray, d_est: np.ndarray, bins=LENGTH_BINS_M
                   ) -> list[tuple[float, float, int, float]]:
  """(low, high, pairs, mean signed d_est - d_gt) per GT-length bin [low, high) with pairs."""
  out = []
  for lo, hi in zip(bins[:-1], bins[1:]):
    m = (d_gt >= lo) & (d_gt < hi)
    if m.any():
      out.append((float(lo), float(hi), int(m.sum()), float(np.mean(d_est[m] - d_gt[m]))))
  return out


def autocorrelation(x: np.ndarray, lags=LAGS) -> dict[int, float]:
  """Pearson correlation of x[k] with x[k + lag] over the pairs where both are finite."""
  x = np.asarray(x, np.float64)
  out = {}
  for lag in lags:
    a, b = x[:-lag], x[lag:]
    ok = np.isfinite(a) & np.isfinite(b)
    out[lag] = (float(np.corrcoef(a[ok], b[ok])[0, 1]) if ok.sum() > 2 and a[ok].std() > 0
                and b[ok].std() > 0 else float("nan"))
  return out


def drift_with_gt_pairs(gt: np.ndarray, est: np.ndarray, replace: np.ndarray,
                        segment_m: float = 10.0) -> float:
  """D_scale of `est` after its pairs where `replace` (bool[M]) is set take the GT motion."""
  rel = np.where(np.asarray(replace, bool)[:, None, None], metrics.relative_from_absolute(gt),
                 metrics.relative_from_absolute(est))
  return float(metrics.scale_drift(gt, metrics.chain_relative(rel),
                                   segment_m=segment_m)["scale_drift"])


def _load(run: str, sequence: str) -> tuple[np.ndarray, np.ndarray]:
  est_path = os.path.join(run, "eval", f"{sequence}.txt")
  gt_path = os.path.join(run, "eval", f"{sequence}_gt.txt")
  for path in (est_path, gt_path):
    if not os.path.exists(path):
      raise FileNotFoundError(f"{path}: no such file (expected the trajectories that "
                              f"`python -m experiments.kitti --workdir {run}` writes)")
  gt, est = trajectory_io.read_kitti(gt_path), trajectory_io.read_kitti(est_path)
  if gt.shape != est.shape:
    raise ValueError(f"{est_path}: {len(est)} poses, but {gt_path} has {len(gt)}")
  return gt, est


def report(runs: list[str], sequence: str, *, min_motion_m: float, long_m: float,
           short_m: float, turn_deg: float, segment_m: float) -> str:
  lines = [f"## Sequence {sequence}", ""]
  first_log2, first_d_gt = None, None
  for run in runs:
    gt, est = _load(run, sequence)
    d_gt, d_est, log2 = pair_log2_errors(gt, est, min_motion_m)
    # The same frames: the same GT pair lengths (to 5 cm: a world rendered without the body
    # pitch moves the camera by millimetres differently).
    if first_d_gt is not None and (d_gt.shape != first_d_gt.shape
                                   or not np.allclose(d_gt, first_d_gt, atol=0.05)):
      raise ValueError(f"{run}: sequence {sequence} was evaluated on other frames than in "
                       f"{runs[0]}; runs can only be compared on the same frames")
    moving = np.isfinite(log2)
    # Camera axes: the yaw turns about the camera's y (down) axis.
    rel_gt = metrics.relative_from_absolute(gt)
    turn = np.degrees(np.abs(np.arctan2(rel_gt[:, 0, 2], rel_gt[:, 2, 2])))
    turning = turn > turn_deg
    lines += [f"### {run}", "",
              f"{len(d_gt)} pairs, {int(moving.sum())} moving >= {min_motion_m:g} m; mean |log2 "
              f"scale error| {np.nanmean(np.abs(log2)):.3f}, mean signed {np.nanmean(log2):+.3f}",
              "", f"| GT pair length (m) | straight pairs (GT yaw <= {turn_deg:g} deg) | their mean "
              "signed length error (m) | turning pairs | their error (m) |", "|---|---|---|---|---|"]
    rows: dict[tuple[float, float], list[str]] = {}
    for k, sel in enumerate((moving & ~turning, moving & turning)):
      for lo, hi, n, b in bias_by_length(d_gt[sel], d_est[sel]):
        rows.setdefault((lo, hi), ["0", "-", "0", "-"])[2 * k:2 * k + 2] = [str(n), f"{b:+.3f}"]
    lines += [f"| {lo:.1f}-{hi:.1f} | " + " | ".join(cells) + " |"
              for (lo, hi), cells in sorted(rows.items())]
    ac = autocorrelation(log2)
    lines += ["", "autocorrelation of the per-pair log2 error: "
              + ", ".join(f"lag {k}: {v:.2f}" for k, v in ac.items()), ""]
    classes = {f"short (< {short_m:g} m)": d_gt < short_m, f"long (> {long_m:g} m)": d_gt > long_m,
               f"turning (> {turn_deg:g} deg)": turning}
    drifts = {name: drift_with_gt_pairs(gt, est, m, segment_m) for name, m in classes.items()}
    drift = metrics.scale_drift(gt, est, segment_m=segment_m)["scale_drift"]
    lines += [f"D_scale {drift:.3f}; "
              "with the GT motion for the pairs that are "
              + ", ".join(f"{name} [{int(classes[name].sum())}]: {d:.3f}"
                          for name, d in drifts.items()), ""]
    if first_log2 is None:
      first_log2, first_d_gt = log2, d_gt
    else:
      ok = np.isfinite(first_log2) & np.isfinite(log2)
      lines += [f"correlation of its per-pair log2 errors with {runs[0]}'s: "
                f"{np.corrcoef(first_log2[ok], log2[ok])[0, 1]:.2f}", ""]
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m experiments.scale_errors",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("runs", nargs="+", help="run folders (with eval/<SEQ>.txt, <SEQ>_gt.txt)")
  parser.add_argument("--sequences", default="09,10")
  parser.add_argument("--min-motion", type=float, default=0.5,
                      help="GT pair length below which a pair is a stop (m)")
  parser.add_argument("--long", type=float, default=2.4, help="'long' pairs: GT length above (m)")
  parser.add_argument("--short", type=float, default=1.2, help="'short' pairs: below (m)")
  parser.add_argument("--turn", type=float, default=1.0, help="'turning' pairs: GT yaw above (deg)")
  parser.add_argument("--segment-m", type=float, default=10.0, help="scale-drift stretch (m)")
  args = parser.parse_args(argv)
  for sequence in [s.strip() for s in args.sequences.split(",") if s.strip()]:
    print(report(args.runs, sequence, min_motion_m=args.min_motion, long_m=args.long,
                 short_m=args.short, turn_deg=args.turn, segment_m=args.segment_m))
  return 0


if __name__ == "__main__":
  sys.exit(main())
