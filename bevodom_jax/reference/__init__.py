"""NumPy twins for the parity tests: loops in float64, written from the spec, never the jnp code.

Modules: `geometry` (rays, frustum), `lss` (lift-splat), `correlation`, `deform_conv`, `decoder`
(pose post-processing), `losses`, `metrics` (the KITTI devkit, Umeyama, scale drift), `pairs`
(the authors' training-pair rule, against `bevodom_jax.data.input_pipeline`), `efficientnet_lite`
(the compact encoder's Lite trunk, from the torch state dict).
"""
