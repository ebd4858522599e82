"""The package's structure (ARCHITECTURE.md), checked statically on the source: no import cycle,
no module reaching into another's ``_private`` names, ``jax.jit`` only at the listed public
entry points, and every public name of a subpackage's modules re-exported by its ``__init__``."""

from __future__ import annotations

import ast
import pathlib
import re

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "vtcm_jax"

# the public entry points that may compile (each has a recompile test)
JIT_ALLOWED = {
    "cmgp/api.py": 4,  # add, refit, predict, log_marginal_likelihood
    "dynamics/affordance.py": 1,  # score_pushes
    "dynamics/push.py": 1,  # push_rollout
    "filter/estimator.py": 4,  # estimate_batch, models_from_logs' packing, occlusion (2 paths)
    "filter/learn.py": 2,  # loss_fn, loss_and_grad
    "pipelines/demo.py": 2,  # run_loop, run_orders
    "pipelines/sequential.py": 1,  # the loop's learn step, object by object
    "pipelines/study.py": 1,  # run_cell
    "pipelines/synthetic.py": 1,  # make_interactions
    "shape/fit.py": 3,  # fit_superquadrics' prepare, round, polish+finish programs
    "shape/segmentation.py": 1,  # segment
    "sim/robot_mjx.py": 1,  # push_batch (the robot push program)
    "sim/rollout.py": 4,  # push_batch, observations, initial_views programs
    "sim/sensors.py": 1,  # push_readings
    "sim/views.py": 1,  # measure's stereo program
    "util/compile_cache.py": 3,  # the stored-program wrapper itself (jax.jit of fn and Exported)
}


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(PKG.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), p


def _imports(tree: ast.Module, name: str, is_pkg: bool):
    """Modules a module imports at module level (and in functions), as dotted names."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module
            if node.level:
                pkg = name if is_pkg else name.rsplit(".", 1)[0]
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + [base])
            out += [(base, a.name) for a in node.names]
    return out


def test_no_import_cycle():
    mods = dict(_modules())
    graph = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        deps = set()
        for base, attr in _imports(tree, name, path.name == "__init__.py"):
            if not base.startswith("vtcm_jax"):
                continue
            full = f"{base}.{attr}" if attr and f"{base}.{attr}" in mods else base
            if full in mods and full != name:
                deps.add(full)
        graph[name] = deps
    state = {}

    def visit(n, stack):
        state[n] = 1
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])


def test_no_private_names_across_modules():
    bad = []
    for name, path in _modules():
        tree = ast.parse(path.read_text())
        for base, attr in _imports(tree, name, path.name == "__init__.py"):
            if base.startswith("vtcm_jax") and attr and attr.startswith("_") \
                    and attr != "__version__":
                bad.append(f"{name}: from {base} import {attr}")
        src = path.read_text()
        for m in re.finditer(r"\b(?:[a-z][a-z_]*)\.(_[a-z][a-z0-9_]*)\b", src):
            obj = src[m.start():m.end()].split(".")[0]
            if obj in ("self", "cls", "jax", "np", "jnp", "os", "sys") \
                    or m.group(1).startswith("__"):
                continue
            if m.group(1) in ("_replace", "_asdict", "_fields", "_impl", "_cache_size"):
                continue
            line = src[: m.start()].count("\n") + 1
            bad.append(f"{path.relative_to(PKG)}:{line}: {obj}.{m.group(1)}")
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_jit_only_at_entry_points():
    found = {}
    for _, path in _modules():
        rel = str(path.relative_to(PKG))
        tree = ast.parse(path.read_text())
        n = 0
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr == "jit" and \
                    isinstance(node.value, ast.Name) and \
                    node.value.id in ("jax", "compile_cache"):
                n += 1
        if n:
            found[rel] = n
    assert found == JIT_ALLOWED


def test_subpackages_re_export_their_public_names():
    missing = []
    for init in sorted(PKG.glob("*/__init__.py")):
        pkg = init.parent
        if pkg.name in ("sim", "cli"):  # modules listed; their names stay module-qualified
            continue
        exported = set()
        for node in ast.parse(init.read_text()).body:
            if isinstance(node, ast.ImportFrom):
                exported |= {a.asname or a.name for a in node.names}
        mods = {p.stem for p in pkg.glob("*.py") if p.stem != "__init__"}
        for p in pkg.glob("*.py"):
            if p.stem == "__init__":
                continue
            for node in ast.parse(p.read_text()).body:
                names = []
                if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                    names = [node.name]
                elif isinstance(node, ast.Assign):
                    names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                for n in names:
                    if not n.startswith("_") and n not in exported and n not in mods \
                            and not (p.stem == "logs" and n == "F"):
                        missing.append(f"{pkg.name}/{p.name}: {n}")
    assert not missing, "public names not listed in their package's __init__:\n" + \
        "\n".join(missing)


def test_public_functions_have_docstrings():
    bare = []
    for _, path in _modules():
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and \
                    not node.name.startswith("_") and ast.get_docstring(node) is None:
                bare.append(f"{path.relative_to(PKG)}: {node.name}")
    assert not bare, "public names without a docstring:\n" + "\n".join(bare)


def test_readme_table_matches_the_tree():
    """Every row of the README's "What is where" table that names a ``vtcm_jax/`` folder names
    each of its modules, and every module it names exists there."""
    readme = (PKG.parent / "README.md").read_text()
    table = readme.split("## What is where", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in table.splitlines() if "`vtcm_jax/" in r]
    folders = set()
    for row in rows:
        folder = re.search(r"`vtcm_jax/(\w+)/`", row).group(1)
        folders.add(folder)
        named = set(re.findall(r"`(?:\w+/)?(\w+)\.py`", row))
        have = {f[:-3] for f in (f.name for f in (PKG / folder).iterdir())
                if f.endswith(".py") and f not in ("__init__.py", "__main__.py")}
        assert named - have == set(), f"{folder}: the README names missing modules"
        assert have - named == set(), f"{folder}: modules the README does not name"
    packages = {d.name for d in PKG.iterdir() if (d / "__init__.py").is_file()}
    assert packages == folders


def test_paths_in_the_docs_exist():
    """Every ``vtcm_jax/...`` or ``tests/...`` file that a README or ARCHITECTURE.md names
    exists (paths go stale when modules move)."""
    root = PKG.parent
    docs = ["README.md", "ARCHITECTURE.md", "benchmarks/README.md", "notebooks/README.md"]
    stale = []
    for doc in docs:
        text = (root / doc).read_text()
        for m in re.finditer(r"(?:vtcm_jax|tests)/[\w/]*\w\.py", text):
            if not (root / m.group(0)).exists():
                stale.append(f"{doc}: {m.group(0)}")
    assert not stale, "stale paths:\n" + "\n".join(stale)
