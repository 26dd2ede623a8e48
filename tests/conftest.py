"""Test setup: 8 simulated CPU devices, set before JAX starts."""

import os

os.environ.setdefault("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in os.environ["XLA_FLAGS"]:
  os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=8"
# Importing bevodom_jax (which does not import JAX) sets the YNNPACK fusion kinds the commands run:
# the CPU YNNPACK fusion miscompiles correlation-like expressions (bevodom_jax/__init__.py).
import bevodom_jax  # noqa: E402,F401
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
  """(cwd, workdir) of one `python -m experiments.kitti --config smoke` run, shared by the suite."""
  cwd = tmp_path_factory.mktemp("smoke")
  env = dict(os.environ, PYTHONPATH=_REPO)
  env.pop("XLA_FLAGS", None)  # a fresh process: one device, like a user's first run
  out = subprocess.run([sys.executable, "-m", "experiments.kitti", "--config", "smoke",
                        "--workdir", "run"], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=900)
  assert out.returncode == 0, out.stderr[-4000:]
  return cwd, os.path.join(cwd, "run")
