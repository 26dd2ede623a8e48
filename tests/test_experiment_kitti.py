"""End to end: `python -m experiments.kitti --config smoke`, its outputs, and its bad input."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from bevodom_jax.eval import trajectory_io
from bevodom_jax.reference import metrics as ref
from data_prep import fake_kitti

import _train_testlib as lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(args, cwd, timeout=900):
  env = dict(os.environ, PYTHONPATH=REPO)
  env.pop("XLA_FLAGS", None)  # a fresh process: one device, like a user's first run
  return subprocess.run([sys.executable, "-m", "experiments.kitti", *args], cwd=cwd, env=env,
                        capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_smoke_run_writes_every_output(smoke_run):
  _, workdir = smoke_run
  ev = os.path.join(workdir, "eval")
  for name in ("09.txt", "09_gt.txt", "09_classical.txt", "09_mean_motion.txt", "09.tum",
               "09_gt.tum", "09_trajectory.png", "09_scale.png", "metrics.json", "report.md"):
    assert os.path.getsize(os.path.join(ev, name)) > 0, name
  lines = [json.loads(l) for l in open(os.path.join(workdir, "metrics.jsonl"))]
  assert any("train/loss" in l for l in lines)
  est, gt = trajectory_io.read_kitti(os.path.join(ev, "09.txt")), trajectory_io.read_kitti(
      os.path.join(ev, "09_gt.txt"))
  assert est.shape == gt.shape and est.shape[0] == 200  # smoke: frame step 1, 200 frames
  np.testing.assert_allclose(est[0], np.eye(4), atol=1e-9)
  np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-9)


def _cam_to_ego_axes(P):
  C = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
  return C @ P @ np.linalg.inv(C)


@pytest.mark.slow
def test_metrics_json_equals_recomputation_from_the_written_files(smoke_run):
  _, workdir = smoke_run
  ev = os.path.join(workdir, "eval")
  metrics = json.load(open(os.path.join(ev, "metrics.json")))
  gt = trajectory_io.read_kitti(os.path.join(ev, "09_gt.txt"))
  for method, suffix in (("bev_odom", ""), ("classical", "_classical"),
                         ("mean_motion", "_mean_motion")):
    est = trajectory_io.read_kitti(os.path.join(ev, f"09{suffix}.txt"))
    for dof, (g, e) in {"6dof": (gt, est),
                        "3dof": (ref.planar_3dof(_cam_to_ego_axes(gt)),
                                 ref.planar_3dof(_cam_to_ego_axes(est)))}.items():
      got = metrics["09"][method][dof]
      devkit = ref.kitti_rte_rre(g, e)
      rte, rre = devkit["rte_pct"], devkit["rre_deg_per_100m"]
      if got["rte_pct"] is None:  # no 100 m segment fits
        assert not np.isfinite(rte)
      else:
        assert got["rte_pct"] == pytest.approx(rte, rel=1e-6), (method, dof)
        assert got["rre_deg_per_100m"] == pytest.approx(rre, rel=1e-5, abs=1e-6), (method, dof)
      for key, with_scale in (("ate_se3", False), ("ate_sim3", True)):
        ate = ref.ate(g[:, :3, 3], e[:, :3, 3], with_scale)
        mean, rmse = ate["mean"], ate["rmse"]
        assert got[f"{key}_mean_m"] == pytest.approx(mean, rel=1e-6, abs=1e-9), (method, key)
        assert got[f"{key}_rmse_m"] == pytest.approx(rmse, rel=1e-6, abs=1e-9), (method, key)
      drift = ref.scale_drift(g, e, segment_m=10.0)
      assert got["scale_drift"] == pytest.approx(drift["scale_drift"], rel=1e-6), (method, dof)
    pair = metrics["09"][method]["pair"]
    assert pair["pairs"] == len(gt) - 1
    assert all(np.isfinite(pair[k]) for k in ("trans_err_m", "yaw_err_deg", "log2_scale_err"))


@pytest.mark.slow
def test_evo_reads_the_files_and_agrees_on_ate(smoke_run):
  evo_fi = pytest.importorskip("evo.tools.file_interface")
  from evo.core import metrics as evo_metrics
  from evo.core import sync  # noqa: F401
  _, workdir = smoke_run
  ev = os.path.join(workdir, "eval")
  traj_est = evo_fi.read_kitti_poses_file(os.path.join(ev, "09.txt"))
  traj_ref = evo_fi.read_kitti_poses_file(os.path.join(ev, "09_gt.txt"))
  traj_est.align(traj_ref, correct_scale=False)
  ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
  ape.process_data((traj_ref, traj_est))
  got = json.load(open(os.path.join(ev, "metrics.json")))["09"]["bev_odom"]["6dof"]
  assert got["ate_se3_rmse_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse),
                                                rel=1e-5)
  assert got["ate_se3_mean_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.mean),
                                                rel=1e-5)
  tum = evo_fi.read_tum_trajectory_file(os.path.join(ev, "09.tum"))
  assert tum.num_poses == traj_est.num_poses


@pytest.mark.slow
def test_second_invocation_resumes(smoke_run):
  cwd, _ = smoke_run
  out = _run(["--config", "smoke", "--workdir", "run", "--no-baselines"], cwd)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "resuming" in out.stderr


@pytest.mark.slow
def test_checkpoint_that_does_not_match_the_config(smoke_run):
  cwd, workdir = smoke_run
  out = _run(["--config", "smoke", "--workdir", "eval-other", "--eval-only", "--checkpoint",
              os.path.join(workdir, "checkpoints"), "--set", "model.decoder.mlp_width=48"], cwd)
  assert out.returncode == 2, out.stderr[-3000:]
  assert "Traceback" not in out.stderr and "error:" in out.stderr


def test_bad_kitti_root_and_overrides(tmp_path):
  out = _run(["--kitti-root", str(tmp_path), "--workdir", str(tmp_path / "w")], tmp_path)
  assert out.returncode == 2 and "no sequences/ folder" in out.stderr
  assert "Traceback" not in out.stderr
  out = _run(["--config", "smoke", "--set", "train.stepz=3"], tmp_path)
  assert out.returncode == 2 and "unknown config key" in out.stderr


def test_test_sequence_without_poses(tmp_path):
  root = tmp_path / "kitti"
  fake_kitti.write_fake_layout(str(root), {"00": 12, "09": 12})
  os.remove(root / "poses" / "09.txt")
  out = _run(["--config", "smoke", "--kitti-root", str(root), "--workdir", str(tmp_path / "w"),
              "--set", "data.train_sequences=00"], tmp_path)
  assert out.returncode == 2, out.stderr[-2000:]
  assert "poses/09.txt" in out.stderr and "Traceback" not in out.stderr


def _run_learning(args, cwd, timeout=900):
  # The tool's plumbing, not a user's first run: XLA's cheap compiles (~40 of ~110 s saved).
  env = dict(os.environ, PYTHONPATH=REPO, **lib.FAST_COMPILE_ENV)
  env.pop("XLA_FLAGS", None)
  return subprocess.run([sys.executable, "-m", "experiments.learning", *args], cwd=cwd, env=env,
                        capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_learning_curves_on_the_smoke_world(smoke_run):
  cwd, _ = smoke_run  # the smoke world and its TFRecords are cached there
  out = _run_learning(["--config", "smoke", "--minutes", "0.02", "--held-out", "09",
                       "--eval-every", "2", "--max-eval-pairs", "8", "--variant", "base",
                       "--variant", "lr:train.learning_rate=3e-4", "--out", "learn"], cwd)
  assert out.returncode == 0, out.stderr[-4000:]
  rows = [json.loads(l) for l in open(os.path.join(cwd, "learn", "curves.jsonl"))]
  assert {r["variant"] for r in rows} == {"base", "lr"}
  for r in rows:
    assert r["step"] == 0 or r["minutes"] > 0
    for key in ("trans_err_m", "yaw_err_deg", "log2_scale_err"):
      assert np.isfinite(r[key]) and np.isfinite(r[f"mean_motion/{key}"]), key
  # The mean-motion level is a property of the held-out pairs, the same for every variant.
  assert len({round(r["mean_motion/trans_err_m"], 9) for r in rows}) == 1
  assert os.path.getsize(os.path.join(cwd, "learn", "learning.png")) > 0
  table = open(os.path.join(cwd, "learn", "learning.md")).read()
  assert "| base | 0 |" in table and "| lr |" in table
  bad = _run_learning(["--config", "smoke", "--minutes", "1", "--variant", "nonsense"], cwd)
  assert bad.returncode != 0 and "nonsense" in bad.stderr
