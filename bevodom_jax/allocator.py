"""glibc malloc settings for the command-line jobs (Linux CPU): `GLIBC_TUNABLES` set at exec.

XLA:CPU allocates every temporary of a program with malloc and frees it when the program ends.
glibc's defaults hand big blocks back to the kernel (mmap / trim), so each train step faults
its working set in again, 4 KiB at a time: a quarter of the step's CPU time was system time on
the 2-core CPU (README "Benchmarks"). The tunables below keep blocks up to 32 MiB on the heap,
never trim it, and ask for transparent huge pages on what malloc maps (glibc >= 2.35; older
versions ignore unknown tunables). glibc reads them once, at exec, so a command re-executes
itself with them before it starts (`reexec_with_tuned_malloc`, called from the `__main__`
blocks of `experiments/`); importing `bevodom_jax` changes nothing.

Opt out with `BEVODOM_MALLOC=system`; a `GLIBC_TUNABLES` or an `LD_PRELOAD` allocator (tcmalloc,
jemalloc, mimalloc) that the user set is left alone.
"""

from __future__ import annotations

import os
import platform
import sys
from typing import Mapping

# Values: 32 MiB is glibc's largest mmap threshold on 64-bit; 4 GiB of free heap is kept.
GLIBC_TUNABLES = ("glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=4294967296:"
                  "glibc.malloc.hugetlb=1")
OPT_OUT_VAR = "BEVODOM_MALLOC"
OPT_OUT_VALUE = "system"
_PRELOADED = ("tcmalloc", "jemalloc", "mimalloc")


def _is_glibc_linux() -> bool:
  return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def tuned_environ(environ: Mapping[str, str], *, glibc_linux: bool | None = None
                  ) -> dict[str, str] | None:
  """The environment to re-execute with, or None when this process should run as it is: not
  glibc Linux, `BEVODOM_MALLOC=system`, or the user chose the allocator (`GLIBC_TUNABLES` or an
  allocator in `LD_PRELOAD`; a re-executed process has `GLIBC_TUNABLES` too, so it stops)."""
  if not (_is_glibc_linux() if glibc_linux is None else glibc_linux):
    return None
  choice = environ.get(OPT_OUT_VAR, "")
  if choice not in ("", "tuned", OPT_OUT_VALUE):
    raise ValueError(f"{OPT_OUT_VAR}: expected 'tuned' or '{OPT_OUT_VALUE}', got {choice!r}")
  if choice == OPT_OUT_VALUE or "GLIBC_TUNABLES" in environ:
    return None
  if any(name in environ.get("LD_PRELOAD", "") for name in _PRELOADED):
    return None
  return dict(environ, GLIBC_TUNABLES=GLIBC_TUNABLES)


def reexec_with_tuned_malloc() -> None:
  """Replace this process by the same command with `tuned_environ` (returns when there is
  nothing to do). Call it first thing in a `__main__` block: nothing runs twice."""
  env = tuned_environ(os.environ)
  if env is None or not sys.executable or not getattr(sys, "orig_argv", None):
    return
  sys.stdout.flush()
  sys.stderr.flush()
  os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def describe(environ: Mapping[str, str] | None = None) -> str:
  """The allocator this process runs with, in words (for logs and the benchmark's header)."""
  environ = os.environ if environ is None else environ
  preload = environ.get("LD_PRELOAD", "")
  for name in _PRELOADED:
    if name in preload:
      return name
  tunables = environ.get("GLIBC_TUNABLES", "")
  if not tunables:
    return "default (glibc malloc)"
  return ("glibc malloc, tuned (bevodom_jax.allocator)" if tunables == GLIBC_TUNABLES
          else f"glibc malloc, GLIBC_TUNABLES={tunables}")
