"""`bevodom_jax.allocator`: when the commands re-execute with glibc malloc tunables, and that the
re-executed process runs once, with them."""

import os
import subprocess
import sys

import pytest

from bevodom_jax import allocator

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_tuned_environ_adds_the_tunables_on_glibc_linux():
  env = allocator.tuned_environ({"PATH": "/bin"}, glibc_linux=True)
  assert env == {"PATH": "/bin", "GLIBC_TUNABLES": allocator.GLIBC_TUNABLES}
  assert allocator.tuned_environ({allocator.OPT_OUT_VAR: "tuned"}, glibc_linux=True) is not None


@pytest.mark.parametrize("environ", [
    {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"},  # the user's own (or a re-executed process)
    {allocator.OPT_OUT_VAR: allocator.OPT_OUT_VALUE},
    {"LD_PRELOAD": "/usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4"},
    {"LD_PRELOAD": "/opt/lib/libjemalloc.so.2"},
])
def test_tuned_environ_leaves_a_chosen_allocator_alone(environ):
  assert allocator.tuned_environ(environ, glibc_linux=True) is None


def test_tuned_environ_does_nothing_off_glibc_linux():
  assert allocator.tuned_environ({}, glibc_linux=False) is None


def test_tuned_environ_rejects_an_unknown_choice():
  with pytest.raises(ValueError, match=f"{allocator.OPT_OUT_VAR}: expected 'tuned' or 'system', got 'tcmalloc'"):
    allocator.tuned_environ({allocator.OPT_OUT_VAR: "tcmalloc"}, glibc_linux=True)


def test_describe():
  assert allocator.describe({}) == "default (glibc malloc)"
  assert allocator.describe({"GLIBC_TUNABLES": allocator.GLIBC_TUNABLES}) == (
      "glibc malloc, tuned (bevodom_jax.allocator)")
  assert allocator.describe({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}) == (
      "glibc malloc, GLIBC_TUNABLES=glibc.malloc.arena_max=2")
  assert allocator.describe({"LD_PRELOAD": "/x/libtcmalloc_minimal.so.4"}) == "tcmalloc"


@pytest.mark.skipif(allocator.tuned_environ({}) is None, reason="glibc Linux only")
def test_reexec_runs_the_command_once_with_the_tunables(tmp_path):
  """A script that re-executes itself: the part before the call runs twice (once per exec),
  the part after once, in a process that has the tunables and the same arguments."""
  log = tmp_path / "log.txt"
  script = tmp_path / "job.py"
  script.write_text(
      "import os, sys\n"
      "from bevodom_jax import allocator\n"
      f"open({str(log)!r}, 'a').write('start\\n')\n"
      "allocator.reexec_with_tuned_malloc()\n"
      f"open({str(log)!r}, 'a').write('ran ' + os.environ['GLIBC_TUNABLES'] + ' ' + "
      "' '.join(sys.argv[1:]) + '\\n')\n")
  env = {k: v for k, v in os.environ.items()
         if k not in ("GLIBC_TUNABLES", "LD_PRELOAD", allocator.OPT_OUT_VAR)}
  env["PYTHONPATH"] = REPO
  done = subprocess.run([sys.executable, str(script), "--flag", "a b"], env=env,
                        capture_output=True, text=True, timeout=120)
  assert done.returncode == 0, done.stderr
  assert log.read_text().splitlines() == ["start", "start",
                                          f"ran {allocator.GLIBC_TUNABLES} --flag a b"]
  # Opted out: no re-exec, the process keeps glibc's defaults.
  log.unlink()
  done = subprocess.run([sys.executable, "-c", "from bevodom_jax import allocator; "
                         "allocator.reexec_with_tuned_malloc(); import os; "
                         "print(os.environ.get('GLIBC_TUNABLES'))"],
                        env=dict(env, **{allocator.OPT_OUT_VAR: allocator.OPT_OUT_VALUE}),
                        capture_output=True, text=True, timeout=120)
  assert done.returncode == 0 and done.stdout.strip() == "None", done.stderr
