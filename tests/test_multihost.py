"""Multi-host data parallelism on one machine: 2 processes x 4 simulated CPU devices (gloo
collectives over 127.0.0.1), each feeding its own half of every global batch through
`jax.make_array_from_process_local_data`, must train exactly like one process with 8 devices.

Both runs execute the same per-device programs (under shard_map device k computes on row k of
the batch in both); the only cross-device arithmetic is the all-reduce of gradients, metrics and
BatchNorm moments, and gloo sums in another order than the in-process CPU collectives, so the
results are not bitwise equal (seen: loss 3e-7 relative after 2 steps on one machine, 6e-5 on
another, where Adam's first ~lr sign(g) step amplifies the order noise). The yardstick is the
reduction-order noise of the single-process run itself: the same run on row-permuted batches
(same compiled program), the largest deviation over three permutations (one alone under-states
it: on an AMD EPYC host one order gave 1e-5 where two others gave 1.4e-4 and 2e-4 for the grad
norm, and the two-process run 1.4e-4). Required: every logged metric within 3x that noise +
2e-6 relative, and the relative L2 distance of params, Adam moments and BatchNorm statistics
within 3x the largest of the permuted runs' + 1e-6.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax.train import distributed, loop as train_loop, sharding

fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)
WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_train_worker.py")
OVERRIDES = ("train.steps=2", "train.checkpoint_every=2", "train.log_every=1")


def _free_port() -> int:
  with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one_process(tmp_path):
  port = _free_port()
  address = f"127.0.0.1:{port}"
  flags = os.environ.get("XLA_FLAGS", "").replace("--xla_force_host_platform_device_count=8", "")
  env = lib.subprocess_env(XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=4",
                           JAX_PLATFORMS="cpu", JAX_COORDINATOR_BIND_ADDRESS=address)
  workdir = str(tmp_path / "multi")
  procs = []
  for pid in range(2):
    cmd = [sys.executable, WORKER, "--workdir", workdir, "--coordinator-address", address,
           "--num-processes", "2", "--process-id", str(pid)]
    for item in OVERRIDES:
      cmd += ["--set", item]
    procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True))
  outputs = []
  try:
    for proc in procs:
      out, _ = proc.communicate(timeout=420)
      outputs.append(out)
  finally:
    for proc in procs:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
  for pid, (proc, out) in enumerate(zip(procs, outputs)):
    assert proc.returncode == 0, f"process {pid} failed:\n{out[-4000:]}"
  summaries = [json.loads(next(line[8:] for line in out.splitlines()
                               if line.startswith("SUMMARY "))) for out in outputs]
  for summary in summaries:
    assert summary["process_count"] == 2 and summary["num_devices"] == 8
    assert summary["final_step"] == 2
  assert summaries[0]["final_metrics"] == summaries[1]["final_metrics"]

  # The same run in this process (1 process, 8 devices), and its row-permuted twin.
  cfg = lib.test_config(*OVERRIDES)
  single = train_loop.train_and_evaluate(cfg, str(tmp_path / "single"),
                                         train_iter_factory=lib.batch_factory(cfg),
                                         progress=False)
  assert single["process_count"] == 1 and single["num_devices"] == 8
  perms = ([3, 1, 7, 5, 0, 2, 6, 4], [7, 6, 5, 4, 3, 2, 1, 0], [1, 0, 3, 2, 5, 4, 7, 6])

  def permuted_factory(perm):
    def factory(start_step):
      for batch in lib.batch_factory(cfg)(start_step):
        yield {k: v[np.array(perm)] for k, v in batch.items()}
    return factory

  twins = [train_loop.train_and_evaluate(cfg, str(tmp_path / f"permuted{k}"),
                                         train_iter_factory=permuted_factory(perm),
                                         progress=False)
           for k, perm in enumerate(perms)]
  multi = summaries[0]["final_metrics"]
  for name, value in single["final_metrics"].items():
    if name == "finite":
      continue
    noise = max(abs(twin["final_metrics"][name] - value) for twin in twins)
    assert abs(multi[name] - value) <= 3 * noise + 2e-6 * abs(value), (
        f"metric {name}: 2 processes {multi[name]} vs 1 process {value} (noise {noise:.3g})")

  mesh = sharding.make_mesh(cfg.mesh)
  states = {}
  runs = [("multi", workdir), ("single", tmp_path / "single")]
  runs += [(f"permuted{k}", tmp_path / f"permuted{k}") for k in range(len(perms))]
  for name, directory in runs:
    step, states[name] = lib.restore_final(str(directory), cfg, mesh)
    assert step == 2 and int(states[name].step) == 2

  def distance(a, b):
    diff = sum(np.sum((np.asarray(x, np.float64) - y) ** 2)
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    return float(np.sqrt(diff / sum(np.sum(np.asarray(y, np.float64) ** 2)
                                    for y in jax.tree.leaves(b))))

  for part in ("params", "opt_state", "batch_stats"):
    got = distance(getattr(states["multi"], part), getattr(states["single"], part))
    noise = max(distance(getattr(states[f"permuted{k}"], part), getattr(states["single"], part))
                for k in range(len(perms)))
    print(f"{part}: 2 processes vs 1: relative L2 {got:.3g}; permuted twin {noise:.3g}")
    assert got <= 3 * noise + 1e-6, f"{part}: relative L2 {got:.3g} vs noise {noise:.3g}"
  # Only process 0 wrote the metrics.
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    steps = [json.loads(line)["step"] for line in f]
  assert steps == [1, 2]


def test_initialize_single_process_and_flag_errors(monkeypatch):
  for name in ("JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID", "SLURM_NTASKS", "SLURM_PROCID"):
    monkeypatch.delenv(name, raising=False)
  assert distributed.detect_environment() is None
  assert distributed.initialize(config_lib.MeshConfig()) is False
  assert distributed.initialize(config_lib.MeshConfig(num_processes=1)) is False
  with pytest.raises(ValueError, match=r"mesh.process_id \(--process-id\)"):
    distributed.initialize(config_lib.MeshConfig(coordinator_address="127.0.0.1:1234",
                                                 num_processes=2))
  with pytest.raises(ValueError, match="must be < mesh.num_processes"):
    distributed.initialize(config_lib.MeshConfig(coordinator_address="127.0.0.1:1234",
                                                 num_processes=2, process_id=2))
  with pytest.raises(ValueError, match="HOST:PORT"):
    distributed.initialize(config_lib.MeshConfig(coordinator_address="localhost",
                                                 num_processes=2, process_id=0))
  monkeypatch.setenv("SLURM_JOB_ID", "1")
  monkeypatch.setenv("SLURM_NTASKS", "4")
  monkeypatch.setenv("SLURM_PROCID", "0")
  assert distributed.detect_environment() == "slurm"
  monkeypatch.setenv("SLURM_NTASKS", "1")
  assert distributed.detect_environment() is None
  monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "10.0.0.1:1234")
  assert distributed.detect_environment() == "env"
