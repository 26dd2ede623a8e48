"""Exact resume: a run killed with SIGKILL after its step-3 checkpoint is final, then resumed,
ends (step 6) with the same parameters, optimiser state, BatchNorm statistics and loss as an
uninterrupted 6-step run: bitwise, on CPU. Data order resumes through
`train_iter_factory(start_step)`; dropout keys are `fold_in(key, step)`, so nothing else
carries state across the kill.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

import _train_testlib as lib
from bevodom_jax.train import loop as train_loop, sharding, writer

fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)
WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_train_worker.py")


def _wait_for(predicate, timeout_s, proc, what):
  deadline = time.monotonic() + timeout_s
  while time.monotonic() < deadline:
    if predicate():
      return
    if proc.poll() is not None:
      out = proc.stdout.read() if proc.stdout else ""
      raise AssertionError(f"worker exited ({proc.returncode}) before {what}:\n{out[-4000:]}")
    time.sleep(0.2)
  proc.kill()
  raise AssertionError(f"timed out after {timeout_s}s waiting for {what}")


@pytest.mark.slow
def test_sigkill_after_checkpoint_then_resume_is_bitwise(tmp_path):
  cfg = lib.test_config()  # 6 steps, checkpoint every 3, log every 2
  assert (cfg.train.steps, cfg.train.checkpoint_every) == (6, 3)

  # The uninterrupted run, here; it also leaves the compiled step in the persistent cache that
  # the subprocess reads.
  full = str(tmp_path / "full")
  train_loop.train_and_evaluate(cfg, full, train_iter_factory=lib.batch_factory(cfg),
                                progress=False)

  # The run to be killed, in a real subprocess. It blocks when asked for data position 4, i.e.
  # after step 4 ran (one step past the checkpoint, so the resume has to redo it).
  killed = str(tmp_path / "killed")
  marker = str(tmp_path / "blocked")
  proc = subprocess.Popen([sys.executable, WORKER, "--workdir", killed, "--block-at", "4",
                           "--marker", marker], env=lib.subprocess_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  try:
    final_3 = os.path.join(killed, "checkpoints", "3", "_CHECKPOINT_METADATA")
    _wait_for(lambda: os.path.exists(final_3) and os.path.exists(marker), 300, proc,
              "checkpoint 3 to be final and the worker to block at data position 4")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait()
    if proc.stdout:
      proc.stdout.close()
  assert proc.returncode == -signal.SIGKILL
  assert sorted(os.listdir(os.path.join(killed, "checkpoints")), key=str) == ["3"]

  calls = []
  summary = train_loop.train_and_evaluate(cfg, killed, train_iter_factory=lib.batch_factory(
      cfg, calls=calls), progress=False)
  assert calls == [3] and summary["restored_step"] == 3 and summary["final_step"] == 6

  mesh = sharding.make_mesh(cfg.mesh)
  step_full, state_full = lib.restore_final(full, cfg, mesh)
  step_resumed, state_resumed = lib.restore_final(killed, cfg, mesh)
  assert step_full == step_resumed == 6
  lib.assert_trees_equal(state_resumed, state_full, "killed + resumed vs uninterrupted")

  def losses(workdir):
    return {r["step"]: r["train/loss"] for r in writer.read_metrics(workdir) if "train/loss" in r}

  full_losses, resumed_losses = losses(full), losses(killed)
  assert full_losses[6] == resumed_losses[6]
  assert full_losses[2] == resumed_losses[2] and full_losses[4] == resumed_losses[4]
