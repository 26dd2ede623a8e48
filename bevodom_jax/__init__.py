"""bevodom_jax: BEV-ODOM (metric-scale monocular visual odometry through a BEV) in JAX/Flax.

Importing this package never imports TensorFlow; `bevodom_jax.input_pipeline` does, lazily.
"""

import os as _os
import sys as _sys

# XLA's CPU YNNPACK fusion miscompiles broadcast-multiply-reduce-mask expressions of the kind the
# correlation and the model build (jax 0.10.2: wrong values under jit, right eagerly; see DESIGN.md
# "Known backend bugs"). Turn that fusion off unless the user set it; it only exists on CPU.
_YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
if "jax" not in _sys.modules and "xla_cpu_experimental_ynn_fusion_type" not in _os.environ.get(
    "XLA_FLAGS", ""):
  _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _YNN_FLAG).strip()

__version__ = "0.1.0"
