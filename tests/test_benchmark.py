"""The benchmark harness (bevodom_jax/bench/benchmark.py, experiments/benchmark.py) on tiny configs.

Checks that every part runs, that the numbers it derives are consistent (FLOPs of a known matmul,
bytes of a known copy, roofline arithmetic) and that every kernel variant passes parity. Nothing
here asserts a speed.
"""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bevodom_jax import allocator, correlation, lowering, lss, models
from bevodom_jax.bench import benchmark
from experiments.configs import kitti as presets

import _train_testlib as lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# The smoke model's compiles are slow with full optimisation (see tests/test_models.py); the
# harness test checks plumbing and values, not speed.
fast_compiles = pytest.fixture(scope="module")(lib.fast_compiles_fixture)


def test_time_calls_counts_and_stats():
  calls = []

  def call():
    calls.append(1)
    return jnp.zeros(())

  timing = benchmark.time_calls(call, budget_s=0.0, min_iters=4, max_iters=10, warmup=0)
  assert timing["iterations"] == 4 and len(calls) == 4
  assert timing["min_s"] <= timing["median_s"] <= timing["p90_s"]
  # A warm-up call longer than the whole budget: 2 timed calls are enough.
  timing = benchmark.time_calls(call, budget_s=0.0, min_iters=4, max_iters=10, warmup=2)
  assert timing["iterations"] == 2 and len(calls) == 8
  timing = benchmark.time_calls(call, budget_s=1e9, min_iters=1, max_iters=7, warmup=0)
  assert timing["iterations"] == 7


def test_compile_aot_cost_and_memory_of_a_matmul():
  a = jnp.ones((64, 32), jnp.float32)
  b = jnp.ones((32, 16), jnp.float32)
  compiled = benchmark.compile_aot(jnp.matmul, a, b)
  assert compiled.compile_s > 0 and compiled.lower_s > 0
  assert compiled.flops == pytest.approx(2 * 64 * 32 * 16, rel=0.01)
  assert compiled.memory["argument_size_in_bytes"] == (64 * 32 + 32 * 16) * 4
  assert compiled.memory["output_size_in_bytes"] == 64 * 16 * 4
  assert compiled.memory["peak_bytes"] >= (64 * 32 + 32 * 16 + 64 * 16) * 4
  np.testing.assert_allclose(np.asarray(compiled(a, b)), 32.0)
  # Shape-only compile gives the same numbers.
  shapes = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (a, b)]
  assert benchmark.compile_aot(jnp.matmul, *shapes).flops == compiled.flops


def test_fwd_bwd_matches_vjp():
  fn = lambda x, y, z: jnp.sin(x) * y + z
  x, y, z = (jnp.linspace(0.1, 1.0, 5) * k for k in (1.0, 2.0, 3.0))
  g = jnp.arange(5.0)
  out, (dx, dz) = jax.jit(benchmark.fwd_bwd(fn, (0, 2)))(x, y, z, g)
  np.testing.assert_allclose(out, fn(x, y, z), rtol=1e-6)
  np.testing.assert_allclose(dx, jnp.cos(x) * y * g, rtol=1e-6)
  np.testing.assert_allclose(dz, g, rtol=1e-6)


def test_limits_tiny():
  gemm = benchmark.measure_gemm((64, 128), budget_s=0.01)
  assert gemm["flop_per_s"] > 0 and gemm["n"] in (64, 128) and len(gemm["per_size"]) == 2
  bandwidth = benchmark.measure_bandwidth(4 * 2**20, budget_s=0.01)
  assert bandwidth["bytes_per_s"] > 0 and bandwidth["bytes"] == 4 * 2**20
  assert bandwidth["copy_correct"] and bandwidth["in_place"]


def test_roofline_arithmetic():
  limits = {"gemm": {"flop_per_s": 1e11}, "bandwidth": {"bytes_per_s": 1e10}}
  compute = benchmark.roofline({"flops": 1e10, "must_bytes": 1e6, "median_s": 0.5}, limits)
  assert compute["bound"] == "compute" and compute["bound_s"] == pytest.approx(0.1)
  assert compute["fraction_of_bound"] == pytest.approx(0.2)
  assert compute["fraction_of_gemm"] == pytest.approx(0.2)
  memory = benchmark.roofline({"flops": 1e6, "must_bytes": 1e9, "median_s": 0.2}, limits)
  assert memory["bound"] == "memory" and memory["fraction_of_bound"] == pytest.approx(0.5)


def test_targets_from_rows():
  rows = [{"kernel": "lift_splat", "variant": "matmul", "mode": "fwd+bwd", "median_s": 0.2,
           "min_s": 0.2, "lifted_bytes": 1e9, "must_bytes": 1e7},
          {"kernel": "lift_splat", "variant": "cumsum", "mode": "fwd+bwd", "median_s": 4.0,
           "min_s": 2.0},
          {"kernel": "correlation", "variant": "slice", "where": "crop+halo", "mode": "fwd+bwd",
           "median_s": 0.03, "min_s": 0.03},
          {"kernel": "correlation", "variant": "banded", "where": "crop+halo", "mode": "fwd+bwd",
           "median_s": 0.01, "min_s": 0.01},
          {"kernel": "correlation", "variant": "slice", "where": "crop+halo cpu",
           "mode": "fwd+bwd", "median_s": 0.026, "min_s": 0.024},
          {"kernel": "correlation", "variant": "banded", "where": "crop+halo cpu",
           "mode": "fwd+bwd", "median_s": 0.02, "min_s": 0.02}]
  results = {"machine": {"backend": "cpu"}, "config": "cpu", "kernels": rows,
             "limits": {"gemm": {"flop_per_s": 1e11}, "bandwidth": {"bytes_per_s": 1e10}},
             "defaults": {"lift_splat": {"configured": "matmul"},
                          "correlation": {"configured": "slice", "fastest_crop": "banded"},
                          "correlation_preset": {"config": "cpu", "where": "crop+halo cpu",
                                                 "configured": "slice", "fastest": "banded"}},
             "memory": {"config": "paper", "batch": 16, "backend": "cpu", "peak_bytes": 81e9}}
  results["stages"] = [{"variant": "encoder", "lowering": "explicit", "fraction_of_gemm": 0.75},
                       {"variant": "encoder", "lowering": "xla", "fraction_of_gemm": 0.5}]
  results["train"] = [
      {"name": "train_step B=8 devices=1 [explicit, chains of 4]", "batch": 8, "devices": 1,
       "lowering": "explicit", "pairs_per_s": 30.0, "min_s": 0.25, "fraction_of_gemm": 0.3},
      {"name": "train_step B=8 devices=1 [xla]", "batch": 8, "devices": 1, "baseline": True,
       "lowering": "xla", "pairs_per_s": 12.0, "min_s": 0.6, "fraction_of_gemm": 0.2}]
  by_goal = {t["goal"]: t for t in benchmark.targets(results)}
  assert by_goal[">= 0.7 (CPU)"]["value"] == 0.75 and by_goal[">= 0.7 (CPU)"]["met"]
  assert "explicit" in by_goal[">= 0.35 (CPU)"]["name"] and not by_goal[">= 0.35 (CPU)"]["met"]
  assert by_goal[">= 3"]["value"] == pytest.approx(2.5) and not by_goal[">= 3"]["met"]
  assert by_goal[">= 3"]["value_of_minima"] == pytest.approx(2.4)
  assert by_goal[">= 3"]["name"].startswith("train step pairs/s [explicit, chains of 4] / [xla]")
  assert by_goal["<= 0.1"]["value"] == pytest.approx(0.05) and by_goal["<= 0.1"]["met"]
  assert by_goal["<= 0.1"]["value_of_minima"] == pytest.approx(0.1)
  assert by_goal["<= 4"]["value"] == pytest.approx(2.0) and by_goal["<= 4"]["met"]
  assert by_goal["<= 2"]["value"] == pytest.approx(3.0) and not by_goal["<= 2"]["met"]
  assert not by_goal["<= 80 GB"]["met"]
  preset = by_goal["<= 1.25"]  # the preset's configured form at its own shape, 1.3 x slower
  assert "cpu preset's shape [slice" in preset["name"] and not preset["met"]
  assert preset["value"] == pytest.approx(1.3) and preset["value_of_minima"] == pytest.approx(1.2)
  assert benchmark.fastest_variant(rows, "correlation", where="crop+halo") == "banded"


def test_roofline_targets():
  """The two report rows that read the step against the memory and FLOP roofs of its run."""
  own = {"name": "train_step B=8 devices=1 [explicit]", "batch": 8, "devices": 1,
         "lowering": "explicit", "median_s": 0.25, "min_s": 0.2, "pairs_per_s": 32.0,
         "fraction_of_gemm": 0.24, "flops": 6e9, "bytes_accessed": 2e9}
  base = {"name": "train_step B=8 devices=1 [xla]", "batch": 8, "devices": 1, "baseline": True,
          "lowering": "xla", "median_s": 0.5, "min_s": 0.4, "pairs_per_s": 16.0}
  runs = [{"name": "train_step B=8 devices=1 [explicit] (alternating)", "median_s": 0.3,
           "baseline_name": "train_step B=8 devices=1 [xla]", "baseline_median_s": 0.9}]
  results = {"machine": {"backend": "cpu"}, "config": "cpu", "train": [own, base],
             "limits": {"gemm": {"flop_per_s": 1e11}, "bandwidth": {"bytes_per_s": 1e10}},
             "allocators": {"glibc-tuned": {"batch": 8, "median_s": 0.3, "min_s": 0.28,
                                            "runs": runs},
                            "default": {"baseline_median_s": 0.9, "baseline_min_s": 0.8,
                                        "runs": runs}},
             "train_convs": {"batch": 8, "count": 40, "seconds": 0.2, "flops": 5e9}}
  by_name = {t["name"]: t for t in benchmark.targets(results)}
  memory = by_name["train step (cpu, B = 8) median / (XLA's bytes accessed / bandwidth)"]
  assert memory["value"] == pytest.approx(0.25 / 0.2) and memory["met"] is None
  need = by_name["train step FLOP/s / GEMM FLOP/s that 3 x [xla, glibc default, no YNNPACK] "
                 "would take (B = 8)"]
  assert need["value"] == pytest.approx(3 * 6e9 / 0.9 / 1e11) and need["met"] is None
  fresh = [t for t in by_name.values() if "fresh processes" in t["name"]]
  assert len(fresh) == 1 and fresh[0]["value"] == pytest.approx(3.0) and fresh[0]["met"]
  convs = by_name["train step's convolutions + matmuls alone (40, each timed in isolation, "
                  "summed) / the step's median (B = 8)"]
  assert convs["value"] == pytest.approx(0.2 / 0.25) and convs["met"] is None
  floor = by_name["train step's convolutions + matmuls alone / the step time that 3 x [xla, "
                  "glibc default, no YNNPACK] would take (B = 8)"]
  assert floor["value"] == pytest.approx(0.2 / (0.9 / 3)) and floor["met"] is None
  # The fresh-process step 0.3 s, 0.2 s of it convs alone: 0.1 s rest + 5 GFLOP at 100 GFLOP/s.
  ceiling = by_name["train step pairs/s with its convolutions + matmuls at the GEMM rate (the "
                    "rest as measured) / [xla, glibc default, no YNNPACK] (B = 8)"]
  assert ceiling["value"] == pytest.approx(0.9 / (0.1 + 0.05)) and ceiling["met"] is None


def test_live_convs_and_dots_counts_what_runs():
  """Dead convolutions are not counted (the primal conv `jax.vjp` traces inside a custom
  backward), nested jaxprs count once per call, and control flow around them is named."""
  x, w = jnp.ones((2, 8, 8, 3)), jnp.ones((3, 3, 3, 4))
  conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), "SAME",
                                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))
  inner = jax.jit(lambda a: a @ a)

  def f(x, w):
    dead = conv(x, w)  # noqa: F841  (never used)
    m = x.reshape(-1, 3)[:3]
    return jnp.sum(conv(x, w)) + jnp.sum(inner(m)) + jnp.sum(inner(m + 1.0))

  ops, control = benchmark.live_convs_and_dots(jax.make_jaxpr(f)(x, w))
  by_primitive = {}
  for eqn, n in ops:
    by_primitive[eqn.primitive.name] = by_primitive.get(eqn.primitive.name, 0) + n
  assert by_primitive == {"conv_general_dilated": 1, "dot_general": 2} and not control
  # The custom backward of the replicate-padded conv traces its primal VALID conv: dropped.
  grad = jax.grad(lambda x, w: jnp.sum(lowering.conv_replicate_padded(
      x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))), (0, 1))
  ops, _ = benchmark.live_convs_and_dots(jax.make_jaxpr(grad)(x, w))
  # The backward: one input-gradient and one kernel-gradient conv; the forward is not needed.
  assert sum(n for _, n in ops) == 2
  cond = lambda x: jax.lax.cond(x.sum() > 0, lambda a: a @ a, lambda a: a, x)
  assert benchmark.live_convs_and_dots(jax.make_jaxpr(cond)(jnp.ones((3, 3))))[1] == {"cond"}


@pytest.mark.slow
def test_harness_runs_smoke(fast_compiles, monkeypatch, tmp_path):
  fake_tcmalloc = tmp_path / "libtcmalloc_minimal.so.4"  # only passed to the fake runner
  fake_tcmalloc.write_bytes(b"")
  monkeypatch.setattr(benchmark, "TCMALLOC_PATH", str(fake_tcmalloc))
  opts = benchmark.Options(
      config="smoke", batches=(2,), sections=("limits", "kernels", "stages", "inference", "train",
                                              "convs", "memory", "allocators"),
      budget_s=0.02, kernel_config="smoke", kernel_images=2, gemm_sizes=(64,),
      bandwidth_bytes=2**20, memory_config="smoke", memory_batch=2, inference_batches=(1,))
  runner_calls = []

  def fake_runner(config, batch, budget_s, env):
    runner_calls.append((config, batch, env))
    step = 1.0 + len(runner_calls)  # 2, 3, 4, 5, 6, 7 s; the baseline step takes 10 s more
    return {"allocator": "fake", "train": [
        {"name": f"train_step B={batch} devices=1 [explicit]", "batch": batch, "median_s": step,
         "min_s": step - 0.5},
        {"name": f"train_step B={batch} devices=1 [xla]", "batch": batch, "baseline": True,
         "median_s": step + 10, "min_s": step + 9}]}

  logs = []
  results = benchmark.run_benchmark(opts, get_config=presets.get_config, log=logs.append,
                                    allocator_runner=fake_runner)
  json.dumps(results)  # JSON-ready
  # Every variant passed parity and was timed.
  for kind, names in (("lift_splat", lss.SPLATS), ("correlation", correlation.IMPLS)):
    assert set(results["parity"][kind]) == set(names)
    assert all(r["ok"] for r in results["parity"][kind].values()), results["parity"][kind]
  kernel_rows = results["kernels"]
  assert not any(r.get("skipped") for r in kernel_rows)
  assert len(kernel_rows) == 2 * len(lss.SPLATS) + 2 * 2 * len(correlation.IMPLS)
  for row in kernel_rows:
    assert row["median_s"] > 0 and row["iterations"] >= 2 and row["parity_ok"]
    assert row["bound"] in ("compute", "memory") and row["fraction_of_bound"] > 0
  assert all(r["cross_check_rel_err"] < 1e-4 for r in kernel_rows if r["kernel"] == "lift_splat")
  assert results["defaults"]["correlation"]["configured"] == correlation.default_impl()
  # Stages compose to the full model with every correlation form.
  assert set(results["composition"]) == {"default", *correlation.IMPLS}
  assert all(r["ok"] for r in results["composition"].values()), results["composition"]
  stages = {r["variant"]: r for r in results["stages"]}
  assert list(stages) == ["encoder", "lift_splat", "correlation", "decoder"]
  assert results["stages"][0]["flops"] > 0
  # The smoke preset's "columns" splat takes its fast branch on the KITTI rig; FLOPs count that
  # branch, not both lax.cond branches.
  assert results["columns_fast_path"]
  for row in [r for r in kernel_rows if r["variant"] == "columns"] + [stages["lift_splat"]]:
    assert 0 < row["flops"] < row["flops_all_cond_branches"], row["name"]
  (infer,) = results["inference"]
  assert infer["pairs"] == 1 and infer["frames_per_s"] > 0
  # The preset's lowering ("auto" -> "explicit" on CPU) and the plain-XLA baseline, same batch.
  # The preset's step, then the same step alternating with the plain-XLA baseline (smoke's
  # batch 2: no frame-sharing row, chains of 4).
  train, alternating, baseline = results["train"]
  assert train["lowering"] == lowering.resolve("auto") != "xla" == baseline["lowering"]
  assert baseline["baseline"] and baseline["pair_chain_length"] == 1
  assert alternating["name"].endswith("(alternating)") and alternating["batch"] == 2
  assert baseline["iterations"] >= 6 and alternating["iterations"] >= 6  # 3 turns of >= 2
  assert baseline["finite"] and baseline["batch"] == 2 and baseline["pairs_per_s"] > 0
  assert [r["lowering"] for r in results["stages"]] == [train["lowering"]] * 4 + ["xla"] * 4
  assert train["finite"] and train["batch"] == 2 and train["pairs_per_s"] > 0
  assert train["flops"] > results["stages"][0]["flops"]  # fwd + bwd of 2 pairs > 1 fwd stage
  assert results["memory"]["peak_bytes"] > results["memory"]["state_bytes"] > 0
  # The step's convolutions and matmuls (fast branch of the splat: no control flow left): most
  # of its FLOPs, each timed.
  convs = results["train_convs"]
  assert convs["count"] >= convs["distinct"] > 5 and convs["seconds"] > 0
  assert 0.5 * train["flops"] < convs["flops"] <= 1.01 * train["flops"]
  assert all(r["median_s"] > 0 and r["count"] >= 1 for r in convs["largest"])
  # Alternating default, glibc-tuned, tcmalloc: the environments the child processes get.
  envs = [c[2] for c in runner_calls]
  assert [e.get("LD_PRELOAD") for e in envs] == [None, None, benchmark.TCMALLOC_PATH] * 2
  assert [e.get("GLIBC_TUNABLES") for e in envs] == [None, allocator.GLIBC_TUNABLES, None] * 2
  assert envs[0][allocator.OPT_OUT_VAR] == allocator.OPT_OUT_VALUE  # no re-exec with tunables
  # The baseline's program: no YNNPACK fusion; the others keep the commands' (inherited).
  assert envs[0]["XLA_FLAGS"].split()[-1] == "--xla_cpu_experimental_ynn_fusion_type="
  assert all("XLA_FLAGS" not in e for e in envs[1:3])
  allocs = results["allocators"]
  assert allocs["default"]["median_s"] == 3.5  # median of 2 s and 5 s
  assert allocs["default"]["baseline_median_s"] == 13.5 and allocs["default"]["min_s"] == 1.5
  assert allocs["glibc-tuned"]["median_s"] == 4.5  # 3 s and 6 s
  assert allocs["tcmalloc"]["pairs_per_s"] == pytest.approx(2 / 5.5)
  by_name = {t["name"]: t for t in results["targets"]}
  names = set(by_name)
  assert any("cumsum" in n for n in names) and any("peak memory" in n for n in names)
  assert any("[explicit] / [xla]" in n for n in names)
  (fresh,) = [t for n, t in by_name.items() if "fresh processes" in n]
  assert "[explicit, glibc-tuned] / [xla, glibc default, no YNNPACK]" in fresh["name"]
  assert fresh["value"] == pytest.approx(13.5 / 4.5)  # the default's baseline / tuned preset
  assert fresh["value_of_minima"] == pytest.approx(11.0 / 2.5) and fresh["met"]
  table = benchmark.format_table(kernel_rows)
  assert all(f"lift_splat[{s}] fwd+bwd" in table for s in lss.SPLATS)
  section = benchmark.markdown_section(results)
  assert "Limits: fp32 GEMM" in section and "allocator" in section and "| target (" in section
  assert "Allocators (train section" in section and "glibc-tuned 0.44" in section
  assert "Convolutions and matmuls of the train step (B = 2)" in section


def test_stages_time_the_refinement(fast_compiles):
  """With `model.decoder.refine` the stage chain ends in the refine stage (its own decoder's
  variables), composes to the full model's refined pose, and is timed as a fifth stage."""
  cfg = presets.get_config("smoke")
  model_cfg = dataclasses.replace(cfg.model, decoder=dataclasses.replace(cfg.model.decoder,
                                                                         refine=True))
  model = models.build_model(model_cfg)
  images, K, cam_to_ego = (jnp.asarray(x) for x in benchmark.model_inputs(cfg.data, 2))
  variables = jax.jit(lambda k: model.init(k, images, K, cam_to_ego, train=False))(
      jax.random.key(0))
  composition = benchmark.check_stage_composition(model, model_cfg, variables, images, K,
                                                  cam_to_ego)
  chain = composition.pop("chain")
  assert all(r["ok"] for r in composition.values()), composition
  assert list(chain) == ["encoder", "lift_splat", "correlation", "decoder", "refine"]
  assert set(chain["refine"][0][0]["params"]) == {"refine_decoder"}
  # The refined pose is not the first decoder's (else the check above could not tell them apart).
  first, refined = chain["decoder"][1], chain["refine"][1]
  assert float(jnp.abs(first["xy"] - refined["xy"]).max()) > 1e-6
  rows = benchmark.bench_stages(chain, benchmark.model_stages(model_cfg, cfg.data.image_hw),
                                budget_s=0.01)
  assert [r["variant"] for r in rows] == list(chain)
  assert all(r["median_s"] > 0 and r["flops"] > 0 for r in rows)


def test_with_ynn_fusion_types_replaces_only_that_flag():
  flags = "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type=a,b"
  assert benchmark.with_ynn_fusion_types(flags, "") == (
      "--xla_force_host_platform_device_count=2 --xla_cpu_experimental_ynn_fusion_type=")
  assert benchmark.with_ynn_fusion_types("", "individual_dot") == (
      "--xla_cpu_experimental_ynn_fusion_type=individual_dot")


def test_unknown_section_is_an_error():
  with pytest.raises(ValueError, match="unknown"):
    benchmark.run_benchmark(benchmark.Options(sections=("limits", "warp-drive")),
                            get_config=presets.get_config)


@pytest.mark.slow
def test_cli_limits_with_simulated_devices(tmp_path):
  out = tmp_path / "limits.json"
  md = tmp_path / "section.md"
  env = dict(os.environ, XLA_FLAGS="")  # the CLI sets the device count itself
  for key in ("GLIBC_TUNABLES", "LD_PRELOAD", allocator.OPT_OUT_VAR):  # it sets the allocator too
    env.pop(key, None)
  done = subprocess.run(
      [sys.executable, "-m", "experiments.benchmark", "--only", "limits", "--devices", "3",
       "--budget", "0.01", "--json", str(out), "--markdown", str(md)],
      cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-3000:]
  results = json.loads(out.read_text())
  assert results["machine"]["device_count"] == 3
  assert "xla_cpu_experimental_ynn_fusion_type" in results["machine"]["xla_flags"]
  if allocator.tuned_environ({}) is not None:  # glibc Linux: the CLI re-executed itself once
    assert results["machine"]["glibc_tunables"] == allocator.GLIBC_TUNABLES
    assert results["machine"]["allocator"] == "glibc malloc, tuned (bevodom_jax.allocator)"
  assert results["limits"]["gemm"]["flop_per_s"] > 0
  assert "Limits: fp32 GEMM" in md.read_text()


def test_cli_rejects_bad_flags():
  from experiments import benchmark as cli

  with pytest.raises(SystemExit):
    cli.parse_args(["--devices", "0"])
  with pytest.raises(SystemExit):
    cli.parse_args(["--only", "nope"])
  with pytest.raises(RuntimeError, match="before JAX"):
    cli._set_device_count(2)  # JAX is already imported in this process


def test_baseline_step_is_plain_xla_without_frame_sharing():
  """The speed-up's baseline: `model.lowering=xla`, `model.correlation.impl=auto`,
  `data.pair_chain_length=1`; none when the preset already is that. Row labels name a set
  correlation form."""
  import dataclasses
  cfg = presets.get_config("cpu")
  assert cfg.model.correlation.impl == "slice"
  chained = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, pair_chain_length=4))
  base = benchmark.baseline_step_config(chained)
  assert base.model.lowering == "xla" and base.data.pair_chain_length == 1
  assert base.model.correlation.impl == "auto"
  assert base.model.encoder == cfg.model.encoder and base.train == cfg.train
  assert benchmark._step_label(chained) == "explicit, slice correlation, chains of 4"
  assert benchmark._step_label(base) == "xla"
  plain = dataclasses.replace(cfg, model=benchmark.baseline_model_config(cfg.model))
  assert benchmark.baseline_step_config(plain) is None
  only_lowering = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, lowering="xla"))
  assert benchmark.baseline_step_config(only_lowering) is not None
