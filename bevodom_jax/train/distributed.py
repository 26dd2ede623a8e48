"""Multi-process start-up: `jax.distributed.initialize` from `MeshConfig` or the environment.

Order of precedence:
1. `mesh.coordinator_address` / `mesh.num_processes` / `mesh.process_id` (command-line flags
   `--coordinator-address`, `--num-processes`, `--process-id` of `experiments.kitti`). All three
   are needed unless `num_processes == 1`.
2. The environment: `JAX_COORDINATOR_ADDRESS` (+ `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`), a SLURM
   job step with more than one task (`srun`), or a Cloud TPU VM (pods: `--worker=all`); jax's own
   cluster detection then fills in what is missing.
3. Otherwise one process: nothing to do.

Must run before any JAX computation; calling it again is a no-op.
"""

from __future__ import annotations

import logging
import os

import jax

from bevodom_jax import config as config_lib

try:  # jax internals: `running_in_cloud_tpu_vm` is set when `import jax` found TPU chips and libtpu
  from jax._src import cloud_tpu_init
except ImportError:  # their layout changed: `detect_environment` falls back to the TPU variables
  cloud_tpu_init = None

logger = logging.getLogger(__name__)

_initialized_by_us = False


def detect_environment() -> str | None:
  """'env' | 'slurm' | 'tpu' | None: the multi-process launcher we run under, if any."""
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    return "env"
  if "SLURM_JOB_ID" in os.environ and int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1 and (
      "SLURM_PROCID" in os.environ):
    return "slurm"
  if cloud_tpu_init is not None:
    if cloud_tpu_init.running_in_cloud_tpu_vm:
      return "tpu"
  elif os.environ.get("TPU_WORKER_HOSTNAMES") or os.environ.get("CLOUD_TPU_TASK_ID"):
    return "tpu"
  return None


def _env_int(name: str) -> int | None:
  value = os.environ.get(name)
  if value in (None, ""):
    return None
  try:
    return int(value)
  except ValueError:
    raise ValueError(f"environment variable {name}={value!r}: expected an integer") from None


def initialize(mesh_cfg: config_lib.MeshConfig, *, timeout_s: int = 300) -> bool:
  """Initialises the JAX distributed runtime if this is a multi-process run.

  Returns True when this process is (now) part of a multi-process job.
  """
  global _initialized_by_us
  if jax.distributed.is_initialized():
    return True
  explicit = (bool(mesh_cfg.coordinator_address) or mesh_cfg.num_processes > 0
              or mesh_cfg.process_id >= 0)
  if explicit:
    if mesh_cfg.num_processes == 1 and mesh_cfg.process_id in (-1, 0):
      return False
    missing = [name for name, unset in (
        ("mesh.coordinator_address (--coordinator-address)", not mesh_cfg.coordinator_address),
        ("mesh.num_processes (--num-processes)", mesh_cfg.num_processes < 1),
        ("mesh.process_id (--process-id)", mesh_cfg.process_id < 0)) if unset]
    if missing:
      raise ValueError("multi-process run: also set " + ", ".join(missing) + f" (got {mesh_cfg})")
    if mesh_cfg.process_id >= mesh_cfg.num_processes:
      raise ValueError(f"mesh.process_id={mesh_cfg.process_id} must be < mesh.num_processes="
                       f"{mesh_cfg.num_processes}")
    if ":" not in mesh_cfg.coordinator_address:
      raise ValueError(f"mesh.coordinator_address={mesh_cfg.coordinator_address!r}: expected "
                       "HOST:PORT")
    logger.info("jax.distributed.initialize(%s, %d processes, id %d)",
                mesh_cfg.coordinator_address, mesh_cfg.num_processes, mesh_cfg.process_id)
    jax.distributed.initialize(coordinator_address=mesh_cfg.coordinator_address,
                               num_processes=mesh_cfg.num_processes,
                               process_id=mesh_cfg.process_id, initialization_timeout=timeout_s)
    _initialized_by_us = True
    return True
  env = detect_environment()
  if env is None:
    return False
  if env == "env" and _env_int("JAX_NUM_PROCESSES") == 1:
    return False
  logger.info("jax.distributed.initialize() from the %s environment", env)
  jax.distributed.initialize(num_processes=_env_int("JAX_NUM_PROCESSES"),
                             process_id=_env_int("JAX_PROCESS_ID"),
                             initialization_timeout=timeout_s)
  _initialized_by_us = True
  return True


def shutdown() -> None:
  """Shuts the runtime down if `initialize` started it (clean exit of multi-process tests)."""
  global _initialized_by_us
  if _initialized_by_us and jax.distributed.is_initialized():
    jax.distributed.shutdown()
  _initialized_by_us = False
