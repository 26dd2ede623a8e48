"""`python -m experiments.nclt --nclt-root DIR`: BEV-ODOM on NCLT (Ladybug3 Cam 5), end to end.

The sessions of the run (train 2012-01-08, 2012-02-04, 2013-04-05; test 2012-03-17 by default)
are read from the NCLT layout (`data_prep.nclt`; docs/datasets.md), converted once into a
KITTI-layout root under the cache (``<cache>/converted/nclt-<root>-<hash>/``, reused while the
sources are unchanged), then run by `experiments.kitti`'s runner: the same TFRecords, training,
evaluation, metrics.json, report.md and flags (--config, --workdir, --set, --eval-only, ...).
Sequence names are the dates with '_' (``--set data.test_sequences=2012_03_17``).

  python -m data_prep.synthetic --layout nclt --out /tmp/nclt --sequences 00,10 --frames 40
  python -m experiments.nclt --nclt-root /tmp/nclt --config smoke --workdir runs/nclt-smoke
  python -m experiments.nclt --nclt-root /data/nclt --config paper --set train.batch_size=16
"""

from __future__ import annotations

import os
import sys
from typing import Any, Sequence

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

from experiments import kitti as runner  # noqa: E402  (sets the environment before JAX)

from bevodom_jax import config as config_lib  # noqa: E402
from data_prep import converted  # noqa: E402
from data_prep import kitti as kitti_build  # noqa: E402
from data_prep import nclt as reader  # noqa: E402
from experiments.configs import nclt as presets  # noqa: E402


def make_convert(kind: str, module: Any, flag: str, layout_hint: str):
  """The runner's `convert` hook: stages the run's sessions of `args.dataset_root` and points
  data.kitti_root at the staged KITTI-layout root."""

  def convert(cfg: config_lib.Config, args: Any, overwrite: bool) -> config_lib.Config:
    root = args.dataset_root
    if not root:
      raise runner.UsageError(f"{flag} DIR is required (a small synthetic one: python -m "
                              f"data_prep.synthetic --layout {layout_hint} --out DIR)")
    root = os.path.abspath(root)
    sessions = list(dict.fromkeys(cfg.data.train_sequences + cfg.data.test_sequences))
    staged = converted.staged_root_for(kind, root, args.cache_dir or
                                       kitti_build.default_cache_dir())
    try:
      module.convert(root, staged, sessions, overwrite=overwrite)
    except converted.ConvertError as e:
      raise runner.UsageError(f"{flag} {root}: {e}") from None
    return config_lib.replace(cfg, "data.kitti_root", staged)

  return convert


def main(argv: Sequence[str] | None = None) -> int:
  return runner.main(argv, parser_kw=dict(
      presets_module=presets, prog="python -m experiments.nclt", description=__doc__,
      root_flag="--nclt-root",
      root_help="an NCLT root (<date>/lb3/Cam5/*.tiff, ground_truth/, cam_params/; "
                "docs/datasets.md)"),
      run_kw=dict(presets_module=presets,
                  convert=make_convert("nclt", reader, "--nclt-root", "nclt")))


if __name__ == "__main__":
  sys.exit(main())
