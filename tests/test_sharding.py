"""Proof of data-parallel scaling: one train step on 1, 2, 4 and 8 devices (same global batch of 8
pairs) gives the same loss, gradients, BatchNorm statistics and parameters; the jit and shard_map
forms agree; the compiled 8-device step communicates only through all-reduce.

Tolerances. Every form computes the same sums in a different order, so the yardstick is the
reduction-order noise of the model itself, measured here: `floor` = the largest deviation of
the same compiled 1-device step run on 4 row-permuted copies of the batch. At init on random
images this model's gradients are ill-conditioned: permuting the batch changes some backbone
gradient entries by ~0.5-3 % of their array's max (fp32, seen on CPU) and the loss by up to
~1e-5 relative, so a fixed 1e-5 is not attainable. We require, against the 1-device step:
- loss and loss terms: |d| <= 3 |floor| + 2e-6 |value|.
- gradients (Adam's first moment after one step, mu = 0.1 (g + wd p)): relative L2 error of
  the whole gradient <= 3 x that of the floor + 1e-6, and per array
  max|d| <= 5 max|floor| + 1e-5 max|mu| + 1e-6 max over all arrays (the last term covers
  arrays whose gradient is mathematically zero, e.g. the bias of a conv that feeds a BatchNorm).
- parameters: Adam's first update is ~lr sign(g); where |g| is far above the noise
  (> 5 max|floor| + 1e-3 max|g| of its array) the sign is certain and |p - p_ref| <= 1e-6
  (lr = 1e-3); elsewhere only Adam's bound |p - p_ref| <= 2 lr holds.
- BatchNorm running statistics: max|d| <= 5 max|floor| + 1e-6 max|s| + 1e-7 per array.
On 8 devices each device holds ONE pair, so device-local BatchNorm statistics would differ from
the global ones by O(1): agreement with the 1-device step shows the statistics are global.
"""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

import _train_testlib as lib
from bevodom_jax import config as config_lib
from bevodom_jax.train import sharding, step as train_lib

CFG = lib.test_config()
fast_compiles = pytest.fixture(scope="module", autouse=True)(lib.fast_compiles_fixture)


@pytest.fixture(scope="module")
def start():
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=8))
  state = train_lib.create_train_state(CFG, mesh, train_lib.init_rngs(CFG.train.seed)[0])
  return lib.host_tree(state), lib.synthetic_batch(CFG, 0)


_RESULTS: dict[tuple[int, str], tuple] = {}


def one_step(start, num_devices: int, form: str):
  """(new state, metrics) as NumPy after one step from the shared initial state."""
  key = (num_devices, form)
  if key not in _RESULTS:
    host_state, host_batch = start
    mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=num_devices))
    rep = sharding.replicated(mesh)
    state = jax.device_put(host_state, rep)
    rng = jax.device_put(train_lib.init_rngs(CFG.train.seed)[1], rep)
    batch = sharding.host_to_global(host_batch, mesh, CFG.train.batch_size)
    step = train_lib.make_train_step(CFG, mesh, form)
    new_state, metrics = step(state, batch, rng)
    _RESULTS[key] = (lib.host_tree(new_state), lib.host_tree(metrics))
  return _RESULTS[key]


def _max_abs(tree) -> list[float]:
  return [float(np.abs(np.asarray(x, np.float64)).max()) for x in jax.tree.leaves(tree)]


def _diff(a, b):
  return jax.tree.map(lambda x, y: np.asarray(x, np.float64) - np.asarray(y, np.float64), a, b)


def _norm(tree) -> float:
  return float(np.sqrt(sum(np.sum(np.square(x)) for x in jax.tree.leaves(tree))))


_PERMUTATIONS = ([3, 1, 7, 5, 0, 2, 6, 4], [7, 6, 5, 4, 3, 2, 1, 0], [1, 0, 3, 2, 5, 4, 7, 6],
                 [4, 5, 6, 7, 0, 1, 2, 3])


@pytest.fixture(scope="module")
def reference(start):
  """The 1-device step and its reduction-order noise: for every quantity, the largest deviation
  from it over the same 1-device step on row-permuted copies of the batch (same compiled step)."""
  host_state, host_batch = start
  ref_state, ref_metrics = one_step(start, 1, "jit")
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=1))
  rep = sharding.replicated(mesh)
  step = train_lib.make_train_step(CFG, mesh, "jit")
  rng = jax.device_put(train_lib.init_rngs(CFG.train.seed)[1], rep)
  noise = None
  for perm in _PERMUTATIONS:
    permuted = {k: v[np.array(perm)] for k, v in host_batch.items()}
    new_state, metrics = step(jax.device_put(host_state, rep),
                              sharding.host_to_global(permuted, mesh), rng)
    new_state, metrics = lib.host_tree(new_state), lib.host_tree(metrics)
    dev = {"metrics": {k: abs(float(metrics[k]) - float(ref_metrics[k]))
                       for k in ref_metrics if k != "finite"},
           "mu": jax.tree.map(np.abs, _diff(lib.adam_mu(new_state.opt_state),
                                            lib.adam_mu(ref_state.opt_state))),
           "batch_stats": jax.tree.map(np.abs, _diff(new_state.batch_stats,
                                                     ref_state.batch_stats))}
    dev["mu_rel_l2"] = _norm(dev["mu"]) / _norm(lib.adam_mu(ref_state.opt_state))
    noise = dev if noise is None else jax.tree.map(np.maximum, noise, dev)
  return (ref_state, ref_metrics), noise


def assert_step_close(got, ref, noise, what: str):
  (state, metrics), (state_ref, metrics_ref) = got, ref
  assert bool(metrics["finite"]) and bool(metrics_ref["finite"])
  assert int(state.step) == int(state_ref.step) == 1
  for name, floor in noise["metrics"].items():
    value, value_ref = float(metrics[name]), float(metrics_ref[name])
    assert abs(value - value_ref) <= 3 * floor + 2e-6 * abs(value_ref), (
        f"{what}: metric {name}: {value} vs {value_ref} (permutation noise {floor:.3g})")

  mu, mu_ref = lib.adam_mu(state.opt_state), lib.adam_mu(state_ref.opt_state)
  err = _diff(mu, mu_ref)
  rel_err = _norm(err) / _norm(mu_ref)
  assert rel_err <= 3 * float(noise["mu_rel_l2"]) + 1e-6, (
      f"{what}: gradient relative L2 error {rel_err:.3g} vs permutation noise "
      f"{float(noise['mu_rel_l2']):.3g}")
  global_max = max(_max_abs(mu_ref))
  lr = float(metrics_ref["lr"])
  names = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(mu_ref)[0]]
  for name, g_ref, e, n, p, p_ref in zip(names, jax.tree.leaves(mu_ref), jax.tree.leaves(err),
                                         jax.tree.leaves(noise["mu"]),
                                         jax.tree.leaves(state.params),
                                         jax.tree.leaves(state_ref.params)):
    leaf_max, noise_max = float(np.abs(g_ref).max()), float(np.max(n))
    bound = 5 * noise_max + 1e-5 * leaf_max + 1e-6 * global_max
    assert float(np.abs(e).max()) <= bound, (
        f"{what}: gradient {name}: max |diff| {np.abs(e).max():.3g} > {bound:.3g} (array max "
        f"{leaf_max:.3g}, permutation noise {noise_max:.3g})")
    certain = np.abs(g_ref) > 5 * noise_max + 1e-3 * leaf_max
    param_err = np.abs(np.asarray(p, np.float64) - p_ref)
    if certain.any():
      assert param_err[certain].max() <= 1e-6, f"{what}: param {name}: {param_err[certain].max()}"
    assert param_err.max() <= 2 * lr * (1 + 1e-3), f"{what}: param {name} beyond Adam's bound"

  flat_bs = jax.tree_util.tree_flatten_with_path(state_ref.batch_stats)[0]
  assert flat_bs, "the model has BatchNorm statistics"
  for (path, s_ref), s, n in zip(flat_bs, jax.tree.leaves(state.batch_stats),
                                 jax.tree.leaves(noise["batch_stats"])):
    e = float(np.abs(np.asarray(s, np.float64) - s_ref).max())
    bound = 5 * float(np.max(n)) + 1e-6 * float(np.abs(s_ref).max()) + 1e-7
    assert e <= bound, f"{what}: batch_stats {jax.tree_util.keystr(path)}: {e:.3g} > {bound:.3g}"


@pytest.mark.slow
@pytest.mark.parametrize("num_devices", [2, 4, 8])
def test_step_matches_one_device(start, reference, num_devices):
  ref, noise = reference
  assert_step_close(one_step(start, num_devices, "shard_map"), ref, noise,
                    f"shard_map on {num_devices} devices vs 1 device")


@pytest.mark.slow
def test_jit_and_shard_map_forms_agree(start, reference):
  ref, noise = reference
  assert_step_close(one_step(start, 8, "jit"), ref, noise, "jit on 8 devices vs 1 device")
  # Both 8-device forms against each other, with the same yardstick.
  assert_step_close(one_step(start, 8, "jit"), one_step(start, 8, "shard_map"), noise,
                    "jit vs shard_map on 8 devices")


_COLLECTIVE = re.compile(r" (all-reduce|all-gather|all-to-all|ragged-all-to-all|collective-permute|"
                         r"collective-broadcast|reduce-scatter)(?:-start)?\(")


def collectives(hlo_text: str) -> list[tuple[str, str]]:
  """(collective op, op_name metadata) for every collective instruction of a compiled module."""
  out = []
  for line in hlo_text.splitlines():
    match = _COLLECTIVE.search(line)
    if match:
      op_name = re.search(r'op_name="([^"]*)"', line)
      out.append((match.group(1), op_name.group(1) if op_name else ""))
  return out


def _compiled_text(start, form: str) -> str:
  host_state, host_batch = start
  mesh = sharding.make_mesh(config_lib.MeshConfig(num_devices=8))
  rep = sharding.replicated(mesh)
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep),
                          host_state)
  batch = sharding.host_to_global(host_batch, mesh, CFG.train.batch_size)
  rng = jax.device_put(train_lib.init_rngs(0)[1], rep)
  return train_lib.make_train_step(CFG, mesh, form).lower(abstract, batch, rng).compile().as_text()


def test_collectives_unit():
  text = ("  %all-reduce.1 = f32[3]{0} all-reduce(f32[3]{0} %x), channel_id=1, "
          'metadata={op_name="a/b"}\n  %y = f32[8]{0} all-gather(f32[1]{0} %all-reduce.1)\n'
          "  %z = f32[8]{0} add(f32[8]{0} %all-gather, f32[8]{0} %all-gather)\n")
  assert collectives(text) == [("all-reduce", "a/b"), ("all-gather", "")]


def test_default_step_hlo_has_only_all_reduce(start):
  assert CFG.train.step_form == "shard_map"
  found = collectives(_compiled_text(start, "shard_map"))
  kinds = {kind for kind, _ in found}
  assert kinds == {"all-reduce"}, sorted(set(found))


def test_jit_form_hlo_known_partitioner_gathers(start):
  """The GSPMD form: apart from all-reduces, XLA's SPMD partitioner only adds collectives around
  the grouped DCN convolution and the transpose of the decoder's edge padding (DESIGN.md); any
  other activation gather/permute is a regression."""
  found = collectives(_compiled_text(start, "jit"))
  assert ("all-reduce" in {kind for kind, _ in found})
  unexpected = [(kind, name) for kind, name in found if kind != "all-reduce"
                and "depth_net/dcn" not in name and "/pad" not in name]
  assert not unexpected, unexpected
