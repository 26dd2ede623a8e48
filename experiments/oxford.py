"""`python -m experiments.oxford --oxford-root DIR`: BEV-ODOM on Oxford RobotCar (mono_rear).

The sessions of the run (train 2019-01-11-13-24-51, 2019-01-14-14-15-12, 2019-01-15-14-24-38;
test 2019-01-15-13-06-37 by default) are read from the RobotCar layout (`data_prep.oxford`: Bayer
demosaicing, LUT undistortion, INS poses; docs/datasets.md), converted once into a KITTI-layout
root under the cache (``<cache>/converted/oxford-<root>-<hash>/``), then run by
`experiments.kitti`'s runner: the same TFRecords, training, evaluation, metrics.json, report.md
and flags. Sequence names are the session names with '_'.

  python -m data_prep.synthetic --layout oxford --out /tmp/oxford --sequences 00,10 --frames 40
  python -m experiments.oxford --oxford-root /tmp/oxford --config smoke --workdir runs/ox-smoke
"""

from __future__ import annotations

import sys
from typing import Sequence

from bevodom_jax import allocator  # noqa: E402  (sets XLA flags before JAX starts; no JAX import)

if __name__ == "__main__":
  allocator.reexec_with_tuned_malloc()  # glibc reads its malloc tunables at exec only

from experiments import kitti as runner  # noqa: E402  (sets the environment before JAX)

from data_prep import oxford as reader  # noqa: E402
from experiments.configs import oxford as presets  # noqa: E402
from experiments.nclt import make_convert  # noqa: E402


def main(argv: Sequence[str] | None = None) -> int:
  return runner.main(argv, parser_kw=dict(
      presets_module=presets, prog="python -m experiments.oxford", description=__doc__,
      root_flag="--oxford-root",
      root_help="an Oxford RobotCar root (<session>/mono_rear/*.png, <session>/gps/ins.csv, "
                "models/, extrinsics/; docs/datasets.md)"),
      run_kw=dict(presets_module=presets,
                  convert=make_convert("oxford", reader, "--oxford-root", "oxford")))


if __name__ == "__main__":
  sys.exit(main())
