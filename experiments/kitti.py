"""`python -m experiments.kitti`: BEV-ODOM on KITTI odometry, end to end.

With no arguments: generates (or reuses) the synthetic KITTI-layout world, builds (or reuses) the
TFRecords of its sequences (a per-sequence cache under `$BEVODOM_CACHE`, else `runs/cache`, shared
by every split), trains the `cpu` preset, evaluates on the test sequences (09, 10) beside the
classical and mean-motion baselines and writes `<workdir>/eval/{metrics.json, report.md, ...}`.
With `--kitti-root DIR` the same on real KITTI (train 00-08, test 09 and 10).

  python -m experiments.kitti --config cpu-long --workdir runs/long
  python -m experiments.kitti --kitti-root /data/kitti --config paper --set train.batch_size=64
  python -m experiments.kitti --eval-only --checkpoint runs/long/checkpoints/9000 --workdir runs/e

A second invocation with the same `--workdir` resumes from its newest checkpoint.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import sys
from typing import Any, Sequence

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TF is only the input pipeline: no banners

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

import jax  # noqa: E402
from jax.experimental import multihost_utils  # noqa: E402

from bevodom_jax import config as config_lib  # noqa: E402
from bevodom_jax import pretrained as pretrained_lib  # noqa: E402
from bevodom_jax.data import example_spec as spec  # noqa: E402
from bevodom_jax.eval import evaluation  # noqa: E402
from bevodom_jax.eval import inference  # noqa: E402
from bevodom_jax.train import distributed  # noqa: E402
from bevodom_jax.train import loop as train_loop  # noqa: E402
from bevodom_jax.train import step as train_lib  # noqa: E402
from data_prep import kitti as kitti_build  # noqa: E402
from data_prep import kitti_layout  # noqa: E402
from data_prep import synthetic  # noqa: E402
from experiments.configs import kitti as presets  # noqa: E402


class UsageError(Exception):
  """A problem with the user's input: printed without a traceback, exit code 2."""


def parse_args(argv: Sequence[str] | None, *, presets_module: Any = presets,
               prog: str = "python -m experiments.kitti", description: str | None = None,
               root_flag: str = "--kitti-root",
               root_help: str = "a KITTI odometry root (sequences/, poses/); default: the "
                                "synthetic world") -> argparse.Namespace:
  """The runner's flags; `experiments.nclt` / `experiments.oxford` pass their presets and root
  flag (its value lands in `args.kitti_root` only for "--kitti-root", else `args.dataset_root`)."""
  p = argparse.ArgumentParser(prog=prog, description=description or __doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--config", default=presets_module.DEFAULT, choices=presets_module.PRESETS,
                 help=f"preset (default {presets_module.DEFAULT!r}; see "
                      f"{presets_module.__name__.replace('.', '/')}.py)")
  p.add_argument(root_flag, default="", help=root_help,
                 dest="kitti_root" if root_flag == "--kitti-root" else "dataset_root")
  p.add_argument("--workdir", default="",
                 help="run folder (default: a fresh runs/<config>-<time>); reused = resumed")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                 help="config override, e.g. train.steps=100 or data.test_sequences=09,10 "
                      "(repeatable; unknown keys fail)")
  p.add_argument("--cache-dir", default="",
                 help="dataset cache folder (default $BEVODOM_CACHE, else runs/cache): the "
                      "TFRecords of the root go to <cache-dir>/tfrecords/<root>-<hash>/<seq>/, "
                      "shared by every split; data.tfrecord_root=DIR names the folder itself")
  p.add_argument("--overwrite", action="store_true",
                 help="rebuild the run's cached sequences even when up to date")
  p.add_argument("--eval-only", action="store_true", help="skip training; evaluate --checkpoint")
  p.add_argument("--checkpoint", default="",
                 help="with --eval-only: a checkpoint step folder (<workdir>/checkpoints/<step>) "
                      "or a params export folder")
  p.add_argument("--no-baselines", action="store_true",
                 help="skip the classical and mean-motion baselines")
  p.add_argument("--coordinator-address", default="", help="multi-host: host:port of process 0")
  p.add_argument("--num-processes", type=int, default=-1, help="multi-host: process count")
  p.add_argument("--process-id", type=int, default=-1, help="multi-host: this process's index")
  return p.parse_args(argv)


def resolve_config(args: argparse.Namespace, presets_module: Any = presets) -> config_lib.Config:
  cfg = presets_module.get_config(args.config)
  overrides = list(args.overrides)
  if getattr(args, "kitti_root", ""):
    overrides.append(f"data.kitti_root={args.kitti_root}")
  if args.coordinator_address:
    overrides.append(f"mesh.coordinator_address={args.coordinator_address}")
  if args.num_processes >= 0:
    overrides.append(f"mesh.num_processes={args.num_processes}")
  if args.process_id >= 0:
    overrides.append(f"mesh.process_id={args.process_id}")
  if args.no_baselines:
    overrides.append("eval.baselines=false")
  try:
    return config_lib.apply_overrides(cfg, overrides)
  except ValueError as e:
    raise UsageError(f"--set: {e}") from None


def prepare_data(cfg: config_lib.Config, cache_dir: str = "",
                 overwrite: bool = False) -> tuple[config_lib.Config, str]:
  """Generates / checks the KITTI-layout root and builds (or reuses) the TFRecords of the run's
  sequences in the per-sequence cache; returns (cfg with data.tfrecord_root set, root).

  `data.tfrecord_root` set: that folder is the cache (or, holding a manifest.json, a single-folder
  dataset read as is); else `kitti_build.dataset_cache_dir(root, cache_dir)`.
  """
  sequences = list(dict.fromkeys(cfg.data.train_sequences + cfg.data.test_sequences))
  if cfg.data.kitti_root:
    root = os.path.abspath(cfg.data.kitti_root)
    if not os.path.isdir(os.path.join(root, "sequences")):
      raise UsageError(f"--kitti-root {root}: not a KITTI odometry layout (no sequences/ folder; "
                       "expected sequences/NN/image_2/*.png, sequences/NN/calib.txt, poses/NN.txt)")
    for name in cfg.data.test_sequences:
      try:
        seq = kitti_layout.load_sequence(root, name)
      except kitti_layout.KittiFormatError as e:
        raise UsageError(str(e)) from None
      if seq.cam0_poses is None:
        raise UsageError(f"test sequence {name}: {root}/poses/{name}.txt not found; evaluation "
                         "needs ground-truth poses (KITTI has them for 00-10 only)")
  else:
    root = os.path.abspath(cfg.data.synthetic_root)
    if cfg.data.synthetic_frames or cfg.data.synthetic_seed:  # one cached world per parameter set
      root += f"-f{cfg.data.synthetic_frames}-s{cfg.data.synthetic_seed}"
    style = {}
    if cfg.data.synthetic_style != "default":
      root += f"-{cfg.data.synthetic_style}"
      style = {"style": cfg.data.synthetic_style}
    try:
      synthetic.generate(root, sequences, frames=cfg.data.synthetic_frames or None,
                         seed=cfg.data.synthetic_seed, **style)
    except ValueError as e:  # unknown sequence name, a folder of other parameters, ...
      raise UsageError(f"synthetic world {root}: {e}") from None
  tf_root = cfg.data.tfrecord_root
  try:
    if tf_root and os.path.exists(os.path.join(tf_root, spec.MANIFEST_NAME)):
      # A single-folder dataset (`python -m data_prep.kitti --out`): read as is.
      info = spec.read_manifest(tf_root)
      for name in sequences:
        info.sequence(name)
    else:
      tf_root = tf_root or kitti_build.dataset_cache_dir(root, cache_dir)
      kitti_build.build_cache(root, tf_root, sequences, overwrite=overwrite)
  except (kitti_layout.KittiFormatError, kitti_build.BuildError, spec.DatasetError) as e:
    raise UsageError(str(e)) from None
  cfg = config_lib.replace(cfg, "data.tfrecord_root", os.path.abspath(tf_root))
  return cfg, root


def _load_state(cfg: config_lib.Config, checkpoint: str) -> train_lib.TrainState:
  """`inference.load_state`, its errors turned into `UsageError`s (one line, exit code 2)."""
  try:
    return inference.load_state(cfg, checkpoint)
  except inference.CheckpointLoadError as e:
    raise UsageError(str(e)) from None


def run(args: argparse.Namespace, *, presets_module: Any = presets,
        convert: Any = None) -> dict[str, Any]:
  """The whole run. `convert(cfg, args, overwrite) -> cfg`, if given, runs before `prepare_data`
  (another dataset staged as a KITTI-layout root and named in data.kitti_root)."""
  cfg = resolve_config(args, presets_module)
  workdir = args.workdir or os.path.join(
      "runs", f"{cfg.name}-{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
  workdir = os.path.abspath(workdir)
  saved = os.path.join(workdir, "config.json")
  if os.path.exists(saved) and not args.eval_only:
    with open(saved) as f:
      previous = json.load(f)
    current = config_lib.to_dict(cfg)
    changed = [k for k in ("model", "loss") if previous.get(k) != current.get(k)]
    if changed:
      raise UsageError(f"{workdir} holds a run with a different {'/'.join(changed)} config "
                       f"({saved}); use another --workdir or the same --config/--set")
    print(f"resuming the run in {workdir}", file=sys.stderr)
  if args.eval_only and not args.checkpoint:
    raise UsageError("--eval-only needs --checkpoint PATH")
  if args.checkpoint and not args.eval_only:
    raise UsageError("--checkpoint is only used with --eval-only")

  # Re-running or resuming a preset skips its (minutes-long on CPU) compilations.
  jax.config.update("jax_compilation_cache_dir", os.path.abspath(os.path.join("runs", "cache",
                                                                              "jax")))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
  distributed.initialize(cfg.mesh)  # before any JAX computation
  print(f"malloc: {allocator.describe()}", file=sys.stderr)  # README "Benchmarks", allocator

  def prepare(cfg, overwrite=False):
    if convert is not None:
      cfg = convert(cfg, args, overwrite)
    return prepare_data(cfg, args.cache_dir, overwrite)

  if jax.process_count() > 1:
    if jax.process_index() == 0:  # one process writes the (shared) data folders
      prepare(cfg, args.overwrite)
    multihost_utils.sync_global_devices("bevodom_jax: data ready")
    cfg, kitti_root = prepare(cfg)  # finds the data complete
  else:
    cfg, kitti_root = prepare(cfg, args.overwrite)
  if args.eval_only:
    state = _load_state(cfg, args.checkpoint)
    summary: dict[str, Any] = {"checkpoint": os.path.abspath(args.checkpoint)}
  else:
    eval_fn = inference.make_periodic_eval(cfg) if jax.process_count() == 1 else None
    summary = train_loop.train_and_evaluate(cfg, workdir, eval_fn=eval_fn)
    state = _load_state(cfg, os.path.join(workdir, "checkpoints"))

  metrics = {}
  if jax.process_index() == 0:
    metrics = evaluation.evaluate(cfg, inference.make_predict_fn(cfg, state),
                                  cfg.data.tfrecord_root, kitti_root,
                                  os.path.join(workdir, "eval"))
  summary["eval"] = metrics
  summary["workdir"] = workdir
  return summary


def _print_summary(summary: dict[str, Any]) -> None:
  print(f"\nrun folder: {summary['workdir']}")
  for seq, per_method in summary.get("eval", {}).items():
    for method, blocks in per_method.items():
      m = blocks["3dof"]
      print(f"  seq {seq} {method:12s} 3-DoF RTE {m['rte_pct']:.2f} %  "
            f"RRE {m['rre_deg_per_100m']:.2f} deg/100m  ATE(SE3) {m['ate_se3_mean_m']:.2f} m  "
            f"D_scale {m['scale_drift']:.4f}")
  print(f"report: {os.path.join(summary['workdir'], 'eval', 'report.md')}")


def main(argv: Sequence[str] | None = None, *, parser_kw: dict | None = None,
         run_kw: dict | None = None) -> int:
  """The CLI; `parser_kw` / `run_kw` go to `parse_args` / `run` (experiments.nclt, .oxford)."""
  logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
  args = parse_args(argv, **(parser_kw or {}))
  try:
    summary = run(args, **(run_kw or {}))
  except (UsageError, pretrained_lib.PretrainedError) as e:  # bad input: no traceback
    print(f"error: {e}", file=sys.stderr)
    return 2
  _print_summary(summary)
  return 0


if __name__ == "__main__":
  sys.exit(main())
