import os
import shutil
import subprocess
import sys

import pytest

import dail_jax


def test_version_is_semver():
    parts = dail_jax.__version__.split(".")
    assert len(parts) == 3 and all(p.isdigit() for p in parts)


def _xla_passes():
    import importlib.util
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = importlib.util.spec_from_file_location(
        "xla_passes", os.path.join(root, "benchmarks", "xla_passes.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_xla_pass_times_leave_pipelines_out_of_the_sum():
    """benchmarks/xla_passes.py: XLA times a pipeline and its passes with the same line."""
    mod = _xla_passes()
    log = [
        "I1216 hlo_pass_pipeline.cc:303] Running HLO pass pipeline on module jit_a: simplification",
        "I1216 hlo_pass_pipeline.cc:176] HLO pass: algsimp time: 250 ms (250000 us) (cumulative: ...)",
        "I1216 hlo_pass_pipeline.cc:176] HLO pass: algsimp time: 1.5 s (1500000 us) (cumulative: ...)",
        "I1216 hlo_pass_pipeline.cc:176] HLO pass: dce time: 40 us (40 us) (cumulative: ...)",
        "I1216 hlo_pass_pipeline.cc:176] HLO pass: simplification time: 1.8 s (1800000 us) (cumulative: ...)",
        "I1216 hlo_pass_pipeline.cc:303] Running HLO pass pipeline on module jit_b: fusion",
        "I1216 hlo_pass_pipeline.cc:176] HLO pass: priority-fusion time: 2 min (120000000 us) (cumulative: ...)",
    ]
    times, pipelines = mod.pass_times(log)
    assert pipelines == {"simplification", "fusion"}
    assert set(times["jit_a"]) == {"algsimp", "dce"}
    assert (
        abs(times["jit_a"]["algsimp"] - 1.75) < 1e-9 and abs(times["jit_a"]["dce"] - 4e-5) < 1e-12
    )
    assert times["jit_b"]["priority-fusion"] == 120.0


def test_xla_pass_times_follow_threads_and_pipelines_are_timed_by_the_clock():
    """Autotuner candidates compile as their own modules, on other threads and on the main one,
    inside the main module's ``config-assigner`` pass (which shares its pipeline's name): the
    pass's time is the module's it started in, a nested pipeline's own line is left out, and the
    main module's pipelines are timed from start to the module's next pipeline on that thread."""
    mod = _xla_passes()
    pre = "I1217 01:58:"
    log = [
        pre
        + "10.000000    100 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module jit_main: fusion",
        pre + "10.000001    100 hlo_pass_pipeline.cc:211]   HLO pass priority-fusion",
        pre
        + "11.400000    100 hlo_pass_pipeline.cc:206] HLO pass: priority-fusion time: 1.4 s (1400000 us)",
        pre + "11.400001    100 hlo_pass_pipeline.cc:211]   HLO pass simplification",
        pre
        + "11.400002    100 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module jit_main: simplification",
        pre + "11.400003    100 hlo_pass_pipeline.cc:211]   HLO pass algsimp",
        pre
        + "11.500000    100 hlo_pass_pipeline.cc:206] HLO pass: algsimp time: 100 ms (100000 us)",
        pre
        + "11.500001    100 hlo_pass_pipeline.cc:206] HLO pass: simplification time: 100 ms (100000 us)",
        pre
        + "11.500002    100 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module jit_main: config-assigner",
        pre + "11.500003    100 hlo_pass_pipeline.cc:211]   HLO pass config-assigner",
        pre
        + "12.000000    201 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module gemm_fusion_dot.3_computation: p",
        pre + "12.000001    201 hlo_pass_pipeline.cc:211]   HLO pass algsimp",
        pre + "12.020000    201 hlo_pass_pipeline.cc:206] HLO pass: algsimp time: 20 ms (20000 us)",
        pre
        + "12.100000    100 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module gemm_fusion_dot.4_computation: p",
        pre + "12.100001    100 hlo_pass_pipeline.cc:211]   HLO pass dce",
        pre + "12.110000    100 hlo_pass_pipeline.cc:206] HLO pass: dce time: 10 ms (10000 us)",
        pre
        + "12.400000    202 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module cudnn-conv.7: p",
        pre
        + "12.500000    202 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module gemm_fusion_dot.3_computation: q",
        pre
        + "15.000000    100 hlo_pass_pipeline.cc:206] HLO pass: config-assigner time: 3.5 s (3500000 us)",
        pre
        + "15.500000    100 hlo_pass_pipeline.cc:302] Running HLO pass pipeline on module jit_main: scheduling",
    ]
    times, pipelines = mod.pass_times(log)
    assert {"fusion", "simplification", "config-assigner", "p", "q"} <= pipelines
    # config-assigner counts (a pass of that name), simplification does not (a nested pipeline)
    assert times["jit_main"] == {"priority-fusion": 1.4, "algsimp": 0.1, "config-assigner": 3.5}
    assert times["gemm_fusion_dot.3_computation"] == {"algsimp": 0.02}
    assert times["gemm_fusion_dot.4_computation"] == {"dce": 0.01}
    walls = mod.pipeline_walls(log, "jit_main")
    assert [(round(w, 3), name) for w, name, _ in walls] == [
        (4.0, "config-assigner"),
        (1.4, "fusion"),
        (0.1, "simplification"),
    ]
    assert walls[0][2] == {
        "gemm_fusion_dot": (2, 3),
        "cudnn-conv": (1, 1),
    }  # (modules, pipelines run)
    assert walls[1][2] == {}
    assert (
        mod.family("gemm_fusion_dot.12_computation") == "gemm_fusion_dot"
        and mod.family("jit__program") == "jit__program"
    )


# A fresh interpreter: first every third-party module dail_jax imports at module level (some set
# environment variables of their own, e.g. tensorboardX's CRC32C_SW_MODE), then every dail_jax
# module; the environment must not change in the second part.
_IMPORT_ALL = r"""
import ast, importlib, json, os, pkgutil, sys
root = sys.argv[1]
third = set()
for d, _, files in os.walk(os.path.join(root, "dail_jax")):
    for f in files:
        if f.endswith(".py"):
            for node in ast.parse(open(os.path.join(d, f)).read()).body:
                if isinstance(node, ast.Import):
                    third.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    third.update(f"{node.module}.{a.name}" for a in node.names)
                    third.add(node.module)
for name in sorted(n for n in third if n.split(".")[0] != "dail_jax"):
    try:
        importlib.import_module(name)
    except ImportError:  # ``from X import function``: X itself is in the list
        pass
before = dict(os.environ)
sys.path.insert(0, root)
import dail_jax
names = [m.name for m in pkgutil.walk_packages(dail_jax.__path__, "dail_jax.")]
for name in names:
    importlib.import_module(name)
changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k))
print("RESULT " + json.dumps({"modules": names, "changed": changed}))
"""


def test_importing_dail_jax_changes_no_environment_variable():
    """No import-time side effects: XLA_FLAGS and friends are set by entry points (runtime.setup)."""
    import json
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # tests/conftest.py set it here
    r = subprocess.run(
        [sys.executable, "-c", _IMPORT_ALL, root],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads([line for line in r.stdout.splitlines() if line.startswith("RESULT ")][-1][7:])
    assert {"dail_jax.runtime", "dail_jax.evaluation.core", "dail_jax.tasks.overrides"} <= set(
        out["modules"]
    )
    assert out["changed"] == []


# ------------------------------------------------------------------------------ import graph
# The package's layers, lowest first (docs/ARCHITECTURE.md): a module imports from its own layer
# or a lower one, never a higher one. "base" is what every layer may use (process set-up, atomic
# file writes, the CLI error guard). A new module must be given a layer here.
LAYERS = (
    ("base", ("dail_jax", "dail_jax.runtime", "dail_jax.io")),
    ("sim", ("dail_jax.sim",)),
    ("tasks", ("dail_jax.tasks",)),
    ("data", ("dail_jax.data",)),
    ("models", ("dail_jax.models",)),
    ("training", ("dail_jax.training",)),
    ("evaluation", ("dail_jax.evaluation",)),
    ("analysis/deploy", ("dail_jax.analysis", "dail_jax.deploy")),
    ("reproduce", ("dail_jax.reproduce",)),
)
# Upward imports tolerated for now, as (importer, imported); empty: there are none. A new one fails.
KNOWN_UPWARD: set[tuple[str, str]] = set()


def _package_modules(root: str) -> dict[str, str]:
    import os

    out = {}
    for d, _, files in os.walk(os.path.join(root, "dail_jax")):
        for f in files:
            if f.endswith(".py"):
                parts = os.path.relpath(os.path.join(d, f), root)[:-3].split(os.sep)
                out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = os.path.join(d, f)
    return out


def _import_graph(root: str):
    """{module: (module-level dail_jax imports, in-function ones)}, each name resolved to a module
    of the package (``from dail_jax.x import y``: ``dail_jax.x.y`` if that is a module, else
    ``dail_jax.x``). Module level = anywhere outside a function body (also under try/if)."""
    import ast

    mods = _package_modules(root)

    def resolve(name, sub=None):
        if sub and f"{name}.{sub}" in mods:
            return f"{name}.{sub}"
        while name not in mods:
            name = name.rsplit(".", 1)[0]
        return name

    graph = {}
    for mod, path in mods.items():
        top, inner = set(), set()

        def visit(node, in_function):
            for ch in ast.iter_child_nodes(node):
                f = in_function or isinstance(
                    ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
                )
                found = []
                if isinstance(ch, ast.Import):
                    found = [
                        resolve(a.name) for a in ch.names if a.name.split(".")[0] == "dail_jax"
                    ]
                elif (
                    isinstance(ch, ast.ImportFrom)
                    and ch.level == 0
                    and (ch.module or "").split(".")[0] == "dail_jax"
                ):
                    found = [resolve(ch.module, a.name) for a in ch.names]
                (inner if f else top).update(m for m in found if m != mod)
                visit(ch, f)

        with open(path) as fh:
            visit(ast.parse(fh.read()), False)
        graph[mod] = (top, inner - top)
    return graph


def _layer(mod: str) -> int:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(mod == p or (p != "dail_jax" and mod.startswith(p + ".")) for p in prefixes):
            return i
    raise AssertionError(f"{mod} has no layer: add it to LAYERS in tests/test_package.py")


def _root() -> str:
    import os

    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_module_level_imports_form_no_circle():
    graph = {m: top for m, (top, _) in _import_graph(_root()).items()}
    state, circles = {}, []

    def walk(m, path):
        state[m] = "open"
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                circles.append(path[path.index(n) :] + [n])
            elif n not in state:
                walk(n, path + [n])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            walk(m, [m])
    assert circles == [], "import circles: " + "; ".join(" -> ".join(c) for c in circles)


def test_imports_follow_the_layers():
    """sim -> tasks -> data -> models -> training -> evaluation -> analysis/deploy -> reproduce:
    no module imports from a higher layer, at module level or inside a function (an in-function
    import is a dependency too, only a hidden one)."""
    upward = set()
    for mod, (top, inner) in _import_graph(_root()).items():
        for n in top | inner:
            if _layer(n) > _layer(mod):
                upward.add((mod, n))
    names = lambda pairs: ", ".join(
        f"{a} -> {b} ({LAYERS[_layer(a)][0]} -> {LAYERS[_layer(b)][0]})" for a, b in sorted(pairs)
    )
    assert not upward - KNOWN_UPWARD, "upward imports: " + names(upward - KNOWN_UPWARD)
    assert not KNOWN_UPWARD - upward, "fixed, drop from KNOWN_UPWARD: " + names(
        KNOWN_UPWARD - upward
    )


def test_the_graph_sees_the_imports():
    """The checks above read what they should: known edges of both kinds are in the graph."""
    graph = _import_graph(_root())
    assert "dail_jax.tasks.overrides" in graph["dail_jax.tasks.knot_tying"][0]
    assert "dail_jax.tasks.knot_tying" in graph["dail_jax.evaluation.core"][0]
    assert "dail_jax.models.pipeline" in graph["dail_jax.evaluation.core"][0]
    assert "dail_jax.models" in graph["dail_jax.evaluation.inputs"][0]
    assert "dail_jax.training.loop" in graph["dail_jax.reproduce.pipeline"][1]  # in a function
    assert (
        "dail_jax.evaluation.core"
        not in graph["dail_jax.tasks.knot_tying"][0] | graph["dail_jax.tasks.knot_tying"][1]
    )


@pytest.mark.parametrize("cmd", [["check", "."], ["format", "--check", "."]])
def test_the_tree_is_ruff_clean(cmd):
    """One formatter and linter ([tool.ruff] in pyproject.toml); `make lint` runs the same two."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ruff = shutil.which("ruff", path=os.path.dirname(sys.executable)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (pip install -e '.[dev]')")
    r = subprocess.run([ruff, *cmd], cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-1000:]


def test_the_top_of_the_package_holds_only_the_base_and_the_subpackages():
    top = os.path.join(_root(), "dail_jax")
    modules = sorted(f for f in os.listdir(top) if f.endswith(".py"))
    assert modules == ["__init__.py", "io.py", "runtime.py"], modules
    packages = {f for f in os.listdir(top) if os.path.isfile(os.path.join(top, f, "__init__.py"))}
    assert packages == {layer.split(".")[1] for _, ps in LAYERS[1:] for layer in ps}


def test_the_tests_mirror_the_packages():
    """tests/<subpackage>/test_*.py for each dail_jax subpackage's tests; only the whole-package
    checks (layers, CLI hygiene, safe outputs) and the shared helpers sit at the top of tests/."""
    tests = os.path.join(_root(), "tests")
    top = os.path.join(_root(), "dail_jax")
    packages = {f for f in os.listdir(top) if os.path.isfile(os.path.join(top, f, "__init__.py"))}
    folders = {f for f in os.listdir(tests) if os.path.isdir(os.path.join(tests, f))}
    folders -= {"__pycache__"}
    assert folders <= packages, sorted(folders - packages)
    at_top = sorted(f for f in os.listdir(tests) if f.startswith("test_") and f.endswith(".py"))
    assert at_top == ["test_cli.py", "test_package.py", "test_safe_outputs.py"], at_top


def test_the_old_top_level_names_still_import_with_a_warning():
    import importlib

    for old, new in dail_jax.MOVED.items():
        with pytest.warns(DeprecationWarning, match=f"dail_jax.{old} moved to {new}"):
            mod = getattr(dail_jax, old)
        assert mod is importlib.import_module(new)
    with pytest.raises(AttributeError):
        dail_jax.no_such_module


# Modules that import dail_jax inside functions on purpose, each saying why where it does: the
# reproduce pipeline (the CLI sets the scale's XLA flags before JAX is imported) and the sim
# face's lazy attribute (``import dail_jax.sim`` stays light).
DEFERRED_IMPORTS = {"dail_jax.reproduce.pipeline", "dail_jax.sim"}


def test_imports_at_the_top_except_where_deferred_on_purpose():
    graph = _import_graph(_root())
    inside = {m for m, (_, fn) in graph.items() if fn}
    assert inside <= DEFERRED_IMPORTS, sorted(inside - DEFERRED_IMPORTS)
