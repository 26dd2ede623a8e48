"""`python -m experiments.predict`: network input vs the TF pipeline, the evaluation's trajectory,
one encode per frame, no TensorFlow, and its bad input."""

import glob
import os
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

from bevodom_jax import config as config_lib
from bevodom_jax.bench import benchmark
from bevodom_jax.data import input_pipeline
from bevodom_jax.eval import export as export_lib
from bevodom_jax.eval import predict as predict_lib
from bevodom_jax.eval import trajectory_io
from bevodom_jax.train import sharding as sharding_lib
from bevodom_jax.train import step as train_lib
from data_prep import tfrecord_writer
from experiments import benchmark as benchmark_cli
from experiments import predict as predict_cli
from experiments.configs import kitti as presets

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
K_NATIVE = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])
# predict vs the evaluation: the same network on the same inputs, staged (encode once) vs the
# full model on batches of pairs; the chained poses agree to float32 rounding (seen: 8e-6 m).
TRAJ_ATOL = 1e-4


def _frame(h, w, seed):
  rng = np.random.default_rng(seed)
  return cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 2.0)


def _serialized(img, K):
  png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))[1].tobytes()
  return tfrecord_writer.serialize_frame({
      "image/png": png, "image/height": img.shape[0], "image/width": img.shape[1],
      "camera/K": np.asarray(K, np.float32), "camera/cam_to_ego": np.eye(4, dtype=np.float32),
      "pose/ego": np.eye(4), "pose/ego_3dof": np.zeros(3), "sequence/name": "09",
      "sequence/id": 9, "frame/index": 0, "frame/timestamp": 0.0})


@pytest.mark.parametrize("image_hw,rows", [((64, 192), (0.0, 1.0)), ((384, 1216), (0.0, 1.0)),
                                           ((96, 320), (0.3, 0.9)), ((375, 1242), (0.0, 1.0))])
def test_network_input_equals_the_tf_pipeline(image_hw, rows):
  tf = input_pipeline.import_tf()
  img = _frame(375, 1242, 0)
  got = input_pipeline._decode_fn(tf, image_hw, rows)(tf.constant(_serialized(img, K_NATIVE)))
  image, K = predict_lib.network_input(img, K_NATIVE, image_hw, rows)
  np.testing.assert_array_equal(image, got["image"].numpy())  # bit-exact
  np.testing.assert_array_equal(K, got["K"].numpy())
  norm = input_pipeline._normalize_fn(tf, True)({"images": tf.constant(image[None])})["images"]
  np.testing.assert_array_equal(predict_lib.normalize_image(image[None]), norm.numpy())


def test_read_intrinsics_kitti_and_plain(tmp_path):
  P2 = np.concatenate([K_NATIVE, K_NATIVE @ np.array([[0.06], [0.0], [0.0]])], 1)
  (tmp_path / "calib.txt").write_text(
      "P0: " + " ".join(map(str, np.concatenate([K_NATIVE, np.zeros((3, 1))], 1).ravel())) + "\n"
      "P2: " + " ".join(map(str, P2.ravel())) + "\n")
  K, t = predict_lib.read_intrinsics(str(tmp_path / "calib.txt"))
  np.testing.assert_allclose(K, K_NATIVE)
  np.testing.assert_allclose(t, [0.06, 0, 0], atol=1e-12)
  _, t0 = predict_lib.read_intrinsics(str(tmp_path / "calib.txt"), "P0")
  np.testing.assert_array_equal(t0, 0)
  (tmp_path / "K.txt").write_text("\n".join(" ".join(map(str, r)) for r in K_NATIVE))
  K, t = predict_lib.read_intrinsics(str(tmp_path / "K.txt"))
  np.testing.assert_allclose(K, K_NATIVE)
  with pytest.raises(predict_lib.PredictError, match="P3"):
    predict_lib.read_intrinsics(str(tmp_path / "calib.txt"), "P3")


# ---------------------------------------------------------------------------------------------
# A freshly initialised smoke model, exported, on a few frames.


@pytest.fixture(scope="module")
def smoke_export(tmp_path_factory):
  root = tmp_path_factory.mktemp("predict")
  cfg = presets.get_config("smoke")
  state = train_lib.create_train_state(cfg, sharding_lib.make_mesh(cfg.mesh),
                                       jax.random.key(0))
  export_lib.export_params(state, root / "export", config=config_lib.to_dict(cfg))
  frames = root / "frames"
  frames.mkdir()
  for i in range(6):  # 128 x 384: resized to the smoke 64 x 192
    cv2.imwrite(str(frames / f"{i:06d}.png"), _frame(128, 384, i + 1))
  K = K_NATIVE * [[384 / 1242], [128 / 375], [1]]
  (root / "K.txt").write_text("\n".join(" ".join(map(str, r)) for r in K))
  return root


def _args(root, *extra):
  return ["--checkpoint", str(root / "export"), "--images", str(root / "frames"), "--calib",
          str(root / "K.txt"), *extra]


@pytest.mark.parametrize("stride", [1, 2])
def test_each_frame_is_encoded_once(smoke_export, tmp_path, monkeypatch, stride):
  seen = []
  encode = predict_lib.StreamPredictor.encode

  def counted(self, frame):
    seen.append(hash(np.asarray(frame).tobytes()))
    return encode(self, frame)

  monkeypatch.setattr(predict_lib.StreamPredictor, "encode", counted)
  out = tmp_path / "t.txt"
  assert predict_cli.main(_args(smoke_export, "--out", str(out), "--stride", str(stride))) == 0
  n = len(range(0, 6, stride))
  assert len(seen) == n and len(set(seen)) == n  # every frame once, no frame twice
  traj = trajectory_io.read_kitti(out)
  assert traj.shape == (n, 4, 4)
  np.testing.assert_allclose(traj[0], np.eye(4), atol=1e-12)
  assert os.path.getsize(tmp_path / "t.png") > 0


def test_runs_with_tensorflow_unimportable(smoke_export, tmp_path):
  block = tmp_path / "block"
  (block / "tensorflow").mkdir(parents=True)
  (block / "tensorflow" / "__init__.py").write_text(
      "raise ImportError('tensorflow is blocked by the test')\n")
  env = dict(os.environ, PYTHONPATH=f"{block}{os.pathsep}{REPO}")
  env.pop("XLA_FLAGS", None)
  out = tmp_path / "t.tum"
  res = subprocess.run([sys.executable, "-m", "experiments.predict", *_args(
      smoke_export, "--out", str(out), "--format", "tum", "--end", "4")], env=env, cwd=tmp_path,
      capture_output=True, text=True, timeout=600)
  assert res.returncode == 0, res.stderr[-3000:]
  lines = out.read_text().splitlines()
  assert len(lines) == 4 and all(len(line.split()) == 8 for line in lines)
  assert "frames/s end to end" in res.stdout


def _error(capsys, argv):
  assert predict_cli.main(argv) == 2
  err = capsys.readouterr().err
  assert "error: " in err and "Traceback" not in err
  return err


def test_errors(smoke_export, tmp_path, capsys):
  bad = tmp_path / "bad"
  bad.mkdir()
  for name in sorted(os.listdir(smoke_export / "frames"))[:3]:
    (bad / name).write_bytes((smoke_export / "frames" / name).read_bytes())
  (bad / "000001.png").write_bytes(b"not a png")
  out = str(tmp_path / "o.txt")
  base = ["--checkpoint", str(smoke_export / "export"), "--calib", str(smoke_export / "K.txt"),
          "--out", out]
  assert "000001.png" in _error(capsys, base + ["--images", str(bad)])
  empty = tmp_path / "empty"
  empty.mkdir()
  assert "no PNG/JPEG" in _error(capsys, base + ["--images", str(empty)])
  (tmp_path / "K.txt").write_text("\n".join(" ".join(map(str, r)) for r in K_NATIVE))
  assert "does not fit the 384x128" in _error(capsys, _args(smoke_export, "--out", out)[:5] + [
      str(tmp_path / "K.txt"), "--out", out])
  err = _error(capsys, _args(smoke_export, "--out", out, "--config", "smoke", "--set",
                             "model.decoder.mlp_width=48"))
  assert "does not fit the model" in err
  assert "no such folder" in _error(capsys, ["--checkpoint", str(tmp_path / "nope")] + _args(
      smoke_export, "--out", out)[2:])


def test_height_warning(smoke_export, tmp_path, capsys):
  assert predict_cli.main(_args(smoke_export, "--fps-only", "--height", "2.0", "--end", "2")) == 0
  assert "camera height 2 m differs from the 1.65 m" in capsys.readouterr().err


def test_rotation_option_warns_and_is_checked(smoke_export, tmp_path, capsys):
  # The KITTI rig turned by 90 deg about the ego z axis: runs, with a warning.
  turned = "1,0,0,0,0,1,0,-1,0"  # rows of R_z(90 deg) @ CAM_TO_EGO[:3, :3]
  assert predict_cli.main(_args(smoke_export, "--fps-only", "--end", "2",
                                "--cam-to-ego-rotation", turned)) == 0
  assert "rotation differs" in capsys.readouterr().err
  assert "not a rotation" in _error(capsys, _args(smoke_export, "--fps-only",
                                                  "--cam-to-ego-rotation", "1,0,0,0,1,0,0,0,2"))
  assert "9 comma-separated" in _error(capsys, _args(smoke_export, "--fps-only",
                                                     "--cam-to-ego-rotation", "1,0"))


# ---------------------------------------------------------------------------------------------
# The trained smoke model: predict == the evaluation's trajectory.


@pytest.mark.slow
def test_trajectory_equals_the_evaluation(smoke_run, tmp_path):
  cwd, workdir = smoke_run
  (seq,) = glob.glob(os.path.join(cwd, "runs", "cache", "synthetic-smoke*", "sequences", "09"))
  env = dict(os.environ, PYTHONPATH=REPO)
  env.pop("XLA_FLAGS", None)
  out = tmp_path / "09.txt"
  res = subprocess.run([sys.executable, "-m", "experiments.predict", "--checkpoint", workdir,
                        "--images", os.path.join(seq, "image_2"), "--calib",
                        os.path.join(seq, "calib.txt"), "--stride", "1", "--out", str(out)],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
  assert res.returncode == 0, res.stderr[-3000:]
  got = trajectory_io.read_kitti(out)
  want = trajectory_io.read_kitti(os.path.join(workdir, "eval", "09.txt"))  # smoke: step 1
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, atol=TRAJ_ATOL, rtol=0)


def test_benchmark_predict_row(smoke_export):
  assert benchmark_cli.parse_args(["--only", "predict"]).only == ["predict"]
  row = benchmark.bench_predict(presets.get_config("smoke"),
                                export_lib.load_params(smoke_export / "export"), frames=2)
  assert row["encodes"] == 2 + 2  # two warm-up pushes, then one encode per frame
  assert row["model_frames_per_s"] >= row["frames_per_s"] > 0
  section = benchmark.markdown_section({"machine": {
      "date": "d", "cpu": "c", "cpu_count": 2, "memory_gib": 1.0, "device_kind": "cpu",
      "backend": "cpu", "allocator": "a", "jax": "j"}, "config": "smoke", "predict": row})
  assert f"{row['frames_per_s']:.1f} frames/s end to end" in section


def test_video_frames(tmp_path):
  path = str(tmp_path / "v.avi")
  writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 32))
  if not writer.isOpened():
    pytest.skip("OpenCV has no MJPG writer here")
  for i in range(5):
    writer.write(np.full((32, 64, 3), 40 * i, np.uint8))
  writer.release()
  count, frames, times = predict_cli._frames(path, 1, None, 2)
  got = list(frames)
  assert count == 2 and [i for i, _, _ in got] == [1, 3] and times is None
  assert got[0][2].shape == (32, 64, 3) and abs(int(got[1][2].mean()) - 120) <= 3
  with pytest.raises(predict_lib.PredictError, match="no such folder or video"):
    predict_cli._frames(str(tmp_path / "none.mp4"), 0, None, 1)
