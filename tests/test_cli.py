"""CLI hygiene: MJX's "Failed to import warp" print is dropped, so a bad-input call prints one line."""

import importlib.util
import subprocess
import sys

import pytest

from dail_jax import runtime

from _helpers import ROOT, cpu_env


def test_bad_input_prints_exactly_one_line(tmp_path):
    # experiments.evaluate imports mujoco.mjx (through dail_jax.tasks) before it checks its input
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.evaluate",
            "--checkpoint",
            str(tmp_path / "missing"),
            "--task",
            "pick",
            "--out",
            str(tmp_path / "o"),
        ],
        cwd=ROOT,
        env=cpu_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stdout == "", (
        r.stdout
    )  # was: "Failed to import warp: ..." and "Failed to import mujoco_warp: ..."
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "not found" in lines[0], r.stderr


def test_filter_drops_only_the_warp_lines(tmp_path, capsys):
    src = tmp_path / "fake_warp.py"
    src.write_text(
        "import warnings\n"
        "print('Failed to import warp: No module named warp')\n"
        "print('kept line')\n"
        "print('Failed to import mujoco_warp: No module named warp')\n"
        "warnings.warn('other warnings still show')\n"
        "VALUE = 42\n"
    )
    spec = importlib.util.spec_from_file_location("fake_warp", src)
    spec.loader = runtime._QuietLoader(spec.loader)
    mod = importlib.util.module_from_spec(spec)
    with pytest.warns(UserWarning, match="other warnings still show"):
        spec.loader.exec_module(mod)
    assert mod.VALUE == 42
    assert capsys.readouterr().out == "kept line\n"


def test_hook_targets_only_mjx_warp(monkeypatch):
    finder = runtime._QuietFinder()
    assert finder.find_spec("json", None) is None
    assert finder.find_spec("mujoco.mjx", None) is None
    import mujoco.mjx

    spec = finder.find_spec(runtime.WARP_MODULE, mujoco.mjx.__path__)
    assert isinstance(spec.loader, runtime._QuietLoader) and spec.name == runtime.WARP_MODULE
    # as in a fresh CLI process: no hook yet, warp module not imported
    monkeypatch.setattr(
        sys, "meta_path", [f for f in sys.meta_path if not isinstance(f, runtime._QuietFinder)]
    )
    monkeypatch.delitem(sys.modules, runtime.WARP_MODULE, raising=False)
    runtime.quiet_mjx_warp()
    runtime.quiet_mjx_warp()  # idempotent
    assert sum(isinstance(f, runtime._QuietFinder) for f in sys.meta_path) == 1
    assert isinstance(sys.meta_path[0], runtime._QuietFinder)


def test_compile_cache_defaults_and_switches(tmp_path):
    """The CLIs' persistent cache: under XDG_CACHE_HOME by default; the user's directory wins;
    DAIL_JAX_COMPILE_CACHE=0 leaves JAX's default (no persistent cache)."""
    env = {"XDG_CACHE_HOME": str(tmp_path)}
    assert runtime.use_compile_cache(env) == str(tmp_path / "dail_jax" / "jax")
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "dail_jax" / "jax")
    mine = {"JAX_COMPILATION_CACHE_DIR": "/somewhere", "XDG_CACHE_HOME": str(tmp_path)}
    assert (
        runtime.use_compile_cache(mine) == "/somewhere"
        and mine["JAX_COMPILATION_CACHE_DIR"] == "/somewhere"
    )
    off = {"DAIL_JAX_COMPILE_CACHE": "0", "XDG_CACHE_HOME": str(tmp_path)}
    assert runtime.use_compile_cache(off) is None and "JAX_COMPILATION_CACHE_DIR" not in off


def test_importing_experiments_turns_the_cache_on(tmp_path):
    """End to end: a CLI process (``import experiments`` before JAX) sees the directory in jax.config."""
    env = cpu_env(XDG_CACHE_HOME=str(tmp_path))
    env.pop("JAX_COMPILATION_CACHE_DIR")
    code = "import experiments, jax; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == str(tmp_path / "dail_jax" / "jax")


def test_setup_xla_turns_the_cpu_scheduler_off_unless_the_user_named_it():
    """XLA:CPU's concurrency-optimized scheduler hangs MJX batches of >= 32 worlds (runtime.py)."""
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    runtime.setup_xla(env)
    runtime.setup_xla(env)  # idempotent
    assert (
        env["XLA_FLAGS"]
        == f"--xla_force_host_platform_device_count=2 {runtime.CPU_SCHEDULER_FLAG}=false"
    )
    mine = {"XLA_FLAGS": f"{runtime.CPU_SCHEDULER_FLAG}=true"}
    runtime.setup_xla(mine)
    assert mine["XLA_FLAGS"] == f"{runtime.CPU_SCHEDULER_FLAG}=true"
    empty = {}
    runtime.setup_xla(empty)
    assert empty["XLA_FLAGS"] == f"{runtime.CPU_SCHEDULER_FLAG}=false"


def test_importing_experiments_sets_the_xla_flags():
    """A CLI process (``import experiments`` first) runs with the scheduler flag; a library import does not."""
    env = cpu_env()
    env.pop("XLA_FLAGS", None)
    code = "import os, dail_jax; a = os.environ.get('XLA_FLAGS'); import experiments; print(a, os.environ['XLA_FLAGS'])"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", f"{runtime.CPU_SCHEDULER_FLAG}=false"]
