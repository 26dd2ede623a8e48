"""bevodom_jax: BEV-ODOM (metric-scale monocular visual odometry through a BEV) in JAX/Flax.

Importing this package never imports TensorFlow; `bevodom_jax.input_pipeline` does, lazily.
"""

__version__ = "0.1.0"
