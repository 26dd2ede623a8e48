"""Test setup: 8 simulated CPU devices, set before JAX starts."""

import os

os.environ.setdefault("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in os.environ["XLA_FLAGS"]:
  os.environ["XLA_FLAGS"] += " --xla_force_host_platform_device_count=8"
# See bevodom_jax/__init__.py: the CPU YNNPACK fusion miscompiles correlation-like expressions;
# the tests run the fusion kinds the commands run (bevodom_jax.YNN_FUSION_TYPES, kept in step).
if "xla_cpu_experimental_ynn_fusion_type" not in os.environ["XLA_FLAGS"]:
  os.environ["XLA_FLAGS"] += " --xla_cpu_experimental_ynn_fusion_type=individual_dot"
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
