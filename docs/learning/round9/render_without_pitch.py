"""Diagnosis only (ninth round): the default world's test sequences with the body pitch zeroed.

The same drives, layout and look; only `data_prep.world.drive._body_motion`'s pitch (nose up
when accelerating) is replaced by 0, so the camera stays level. Not an option of the generator:

  PYTHONPATH=. python docs/learning/round9/render_without_pitch.py --out runs/cache/synthetic-nopitch \
      --sequences 09,10 --workers 1
  python -m experiments.kitti --config cpu-long --eval-only --checkpoint RUN/checkpoints/4800 \
      --kitti-root runs/cache/synthetic-nopitch --workdir runs/nopitch --no-baselines \
      --set data.train_sequences=09
"""

import sys

import numpy as np

from data_prep import synthetic
from data_prep.world import drive

_body_motion = drive._body_motion


def _level_body_motion(*args, **kwargs):
  pitch, roll, bounce = _body_motion(*args, **kwargs)
  return np.zeros_like(pitch), roll, bounce


drive._body_motion = _level_body_motion  # read at call time by drive.make_trajectory

if __name__ == "__main__":
  sys.exit(synthetic.main(sys.argv[1:]))
