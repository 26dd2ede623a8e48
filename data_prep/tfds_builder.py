"""TFDS builder of the KITTI odometry frames (one split per sequence, one example per frame).

  python -m data_prep.tfds_builder --manual_dir /data/kitti --data_dir /data/tfds
  tfds build data_prep/tfds_builder.py --manual_dir /data/kitti --data_dir /data/tfds

(The `tfds` command of tensorflow-datasets 4.9.10 needs `apache_beam` installed just to start;
`python -m data_prep.tfds_builder` does the same `download_and_prepare` without it.)
The manual dir is a KITTI odometry root, read by `data_prep.kitti_layout`; every sequence with a
poses file becomes a split named by it ("00", "01", ...). The features carry the same content as
the project's own TFRecord records (`bevodom_jax.data.example_spec`): the source PNG bytes
unchanged, K at native resolution from the sequence's P2, cam_to_ego, the 6-DoF and planar ego
poses, ids and timestamps. The training pipeline reads the project's own format (`python -m data_prep.kitti`),
which adds the manifest; this builder is for TFDS users (`tfds.load`).
"""

from __future__ import annotations

import argparse
import importlib.resources
import sys

import numpy as np

try:
  import importlib_resources  # noqa: F401
except ImportError:
  # TFDS 4.9.x uses the `importlib_resources` backport but declares it only for Python < 3.9
  # (tensorflow/datasets#11212); the stdlib module has the same API on 3.11.
  sys.modules["importlib_resources"] = importlib.resources

import tensorflow_datasets as tfds  # noqa: E402

from data_prep import kitti
from data_prep import kitti_layout

_INSTRUCTIONS = """\
Download the KITTI odometry benchmark (https://www.cvlibs.net/datasets/kitti/eval_odometry.php):
the colour images (data_odometry_color.zip), calibration (data_odometry_calib.zip) and ground
truth poses (data_odometry_poses.zip). Unzip them into one folder so that it holds
`sequences/XX/image_2/*.png`, `sequences/XX/calib.txt`, `sequences/XX/times.txt` and
`poses/XX.txt`, and pass that folder as `--manual_dir`.
"""


class KittiOdometryFrames(tfds.core.GeneratorBasedBuilder):
  """KITTI odometry `image_2` frames with calibration and ego poses."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES = {"1.0.0": "Frames, K from P2, cam_to_ego, ego poses (6-DoF and planar)."}
  MANUAL_DOWNLOAD_INSTRUCTIONS = _INSTRUCTIONS

  def _info(self) -> tfds.core.DatasetInfo:
    return self.dataset_info_from_configs(
        description=__doc__,
        features=tfds.features.FeaturesDict({
            "image": tfds.features.Image(shape=(None, None, 3), encoding_format="png"),
            "K": tfds.features.Tensor(shape=(3, 3), dtype=np.float32),
            "cam_to_ego": tfds.features.Tensor(shape=(4, 4), dtype=np.float32),
            "ego_pose": tfds.features.Tensor(shape=(4, 4), dtype=np.float64),
            "ego_pose_3dof": tfds.features.Tensor(shape=(3,), dtype=np.float64),
            "sequence": tfds.features.Text(),
            "sequence_id": tfds.features.Scalar(dtype=np.int64),
            "frame_index": tfds.features.Scalar(dtype=np.int64),
            "timestamp": tfds.features.Scalar(dtype=np.float64),
        }),
        homepage="https://www.cvlibs.net/datasets/kitti/eval_odometry.php",
        disable_shuffling=True,  # keep each split in frame order (odometry needs sequences)
    )

  def _split_generators(self, dl_manager: tfds.download.DownloadManager):
    root = str(dl_manager.manual_dir)
    seqs = kitti.load_sequences(root, None)
    ids = kitti.sequence_ids([s.name for s in seqs])
    return {s.name: self._generate_examples(s, ids[s.name]) for s in seqs}

  def _generate_examples(self, seq, seq_id: int):
    ego = np.asarray(seq.ego_poses(), np.float64)
    ego3 = np.asarray(seq.ego_poses_3dof(), np.float64)
    for i, path in enumerate(seq.image_paths):
      yield f"{seq.name}_{i:06d}", {
          "image": kitti.read_png(path, tuple(seq.image_size)),
          "K": np.asarray(seq.K, np.float32),
          "cam_to_ego": np.asarray(seq.cam_to_ego, np.float32),
          "ego_pose": ego[i],
          "ego_pose_3dof": ego3[i],
          "sequence": seq.name,
          "sequence_id": seq_id,
          "frame_index": i,
          "timestamp": float(seq.times[i]),
      }


def build(manual_dir: str, data_dir: str) -> tfds.core.DatasetBuilder:
  """`tfds build` of this builder: prepares every split under `data_dir`; returns the builder."""
  builder = KittiOdometryFrames(data_dir=data_dir)
  builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(manual_dir=manual_dir))
  return builder


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m data_prep.tfds_builder", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--manual_dir", required=True, help="KITTI odometry root")
  p.add_argument("--data_dir", required=True, help="TFDS data dir to write")
  args = p.parse_args(argv)
  try:
    builder = build(args.manual_dir, args.data_dir)
  except (kitti_layout.KittiFormatError, kitti.BuildError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print({name: split.num_examples for name, split in builder.info.splits.items()})
  return 0


if __name__ == "__main__":
  sys.exit(main())
