"""Regression test for the XLA CPU YNNPACK-fusion miscompile (jax 0.10.2), see DESIGN.md."""

import subprocess
import sys

import pytest

_CASE = """
import os
os.environ.pop("XLA_FLAGS", None)
{prelude}
import jax, jax.numpy as jnp, numpy as np
rng = np.random.default_rng(0)
a = rng.random((5, 2, 64, 64, 8), dtype=np.float32)
b = rng.random((2, 64, 64, 8), dtype=np.float32)
m = rng.random((5, 64, 64), dtype=np.float32)
got = jax.jit(lambda a, b, m: jnp.sum(b[None] * a, -1) * m[:, None])(a, b, m)
print(float(np.abs(np.asarray(got) - np.sum(b[None] * a, -1) * m[:, None]).max()))
"""


def _max_error(prelude: str) -> float:
  out = subprocess.run([sys.executable, "-c", _CASE.format(prelude=prelude)], check=True,
                       capture_output=True, text=True)
  return float(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_importing_bevodom_jax_first_protects_the_jitted_expression():
  # The same expression the correlation builds; rtol-scale error of fp32 sums over 8 channels.
  assert _max_error("import bevodom_jax") < 1e-4


def test_tests_run_the_fusion_kinds_the_commands_run():
  # tests/conftest.py sets the flag before bevodom_jax is imported; it must be the same value.
  import os

  import bevodom_jax
  assert (f"--xla_cpu_experimental_ynn_fusion_type={bevodom_jax.YNN_FUSION_TYPES}"
          in os.environ["XLA_FLAGS"])
