"""The import graph's one-way rules (issue #17): models never import the converters, the
library never imports the test helpers, and checkpoint.py sits below both models and convert;
and (issue #31) no module is over 700 lines, train/ and cli/ have no import cycle, and data/
never imports the command line."""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "singref6d_jax"


def _module_name(path: Path, root: Path) -> str:
    """``a.b.c`` of ``root/a/b/c.py``; ``a.b`` of ``root/a/b/__init__.py``."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, root: Path = PKG.parent) -> set[str]:
    """Absolute module names imported by ``path`` (a file below ``root``; relative imports
    resolved), including imports inside functions."""
    mod = _module_name(path, root)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _offenders(files, banned, root: Path = PKG.parent):
    return sorted(f"{p.relative_to(root)} imports {m}" for p in files for m in _imports(p, root)
                  if any(m == b or m.startswith(b + ".") for b in banned))


def test_helper_resolves_relative_imports(tmp_path):
    # the checker itself can fail: a relative import of the converter is seen
    assert "singref6d_jax.checkpoint" in _imports(PKG / "models" / "depth_anything.py")
    probe = tmp_path / "singref6d_jax" / "models" / "probe.py"
    probe.parent.mkdir(parents=True)
    probe.write_text("from ..convert import common\nfrom . import dpt\n\n"
                     "def f():\n    import testing.configs\n")
    assert _offenders([probe], ["singref6d_jax.convert", "testing"], root=tmp_path) == [
        "singref6d_jax/models/probe.py imports singref6d_jax.convert",
        "singref6d_jax/models/probe.py imports singref6d_jax.convert.common",
        "singref6d_jax/models/probe.py imports testing.configs"]


@pytest.mark.parametrize("where,banned", [
    ("models", ["singref6d_jax.convert", "testing"]),
    ("", ["testing"]),
])
def test_no_upward_imports(where, banned):
    files = sorted((PKG / where).rglob("*.py"))
    assert files
    assert _offenders(files, banned) == []


def test_checkpoint_is_below_models_and_convert():
    assert not {m for m in _imports(PKG / "checkpoint.py") if m.startswith("singref6d_jax")}


# --------------------------------------------- module size, train's import graph, data below cli

def test_no_module_over_700_lines():
    # issue #31: cli.py (933 lines) became the cli/ package; no module grows that far again
    sizes = {str(p.relative_to(PKG.parent)): len(p.read_text().splitlines())
             for p in sorted(PKG.rglob("*.py"))}
    assert sizes and {p: n for p, n in sizes.items() if n > 700} == {}


def _import_graph(pkg_dir: Path, root: Path = PKG.parent) -> dict[str, set[str]]:
    """``{module: the modules of pkg_dir it imports}`` (imports inside functions included).
    An imported name counts as its longest prefix that is a module here: ``from .models import
    ModelSpec`` is an edge to ``.models``, ``from . import x`` one to ``.x``, and
    ``from pkg import name`` (a name re-exported by ``pkg/__init__.py``) one to the package."""
    mods = {_module_name(p, root): p for p in sorted(pkg_dir.rglob("*.py"))}
    packages = {_module_name(p, root) for p in mods.values() if p.name == "__init__.py"}
    graph = {}
    for mod, path in mods.items():
        deps = set()
        for name in _imports(path, root):
            if name in packages:            # a from-import's base, or ``import pkg``
                continue
            while name and name not in mods:
                name = name.rpartition(".")[0]
            if name and name != mod:
                deps.add(name)
        graph[mod] = deps
    return graph


def _find_cycle(graph: dict[str, set[str]]):
    """One import cycle ``[a, b, ..., a]`` of ``graph``, or None when it is acyclic."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                return stack[stack.index(d):] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        state[m] = "done"
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


def test_cycle_check_finds_a_cycle(tmp_path):
    # the checker itself can fail: the models <-> standin cycle issue #31 removed, with one
    # side inside a function, is found; package re-exports and ``from . import`` are not cycles
    pkg = tmp_path / "singref6d_jax" / "train"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .models import build_model\n"
                                     "from .standin import tiny_model\n")
    (pkg / "models.py").write_text("from . import config\n\nclass ModelSpec:\n    pass\n\n"
                                   "def build_model():\n    from .standin import tiny_model\n")
    (pkg / "standin.py").write_text("from singref6d_jax.train.models import ModelSpec\n")
    (pkg / "config.py").write_text("")
    graph = _import_graph(pkg, root=tmp_path)
    assert graph["singref6d_jax.train"] == {"singref6d_jax.train.models",
                                            "singref6d_jax.train.standin"}
    assert graph["singref6d_jax.train.models"] == {"singref6d_jax.train.config",
                                                   "singref6d_jax.train.standin"}
    assert _find_cycle(graph) == ["singref6d_jax.train.models", "singref6d_jax.train.standin",
                                  "singref6d_jax.train.models"]
    (pkg / "standin.py").write_text("from singref6d_jax.train import config\n")
    assert _find_cycle(_import_graph(pkg, root=tmp_path)) is None
    (pkg / "config.py").write_text("def f():\n    from singref6d_jax.train import build_model\n")
    assert _find_cycle(_import_graph(pkg, root=tmp_path)) is not None   # through __init__


@pytest.mark.parametrize("where,edge", [
    ("train", ("models", "standin")),       # build_model's tiny_model; standin -> spec only
    ("cli", ("pose", "inputs")),            # the subcommands never import the cli package
])
def test_package_imports_are_acyclic(where, edge):
    graph = _import_graph(PKG / where)
    a, b = (f"singref6d_jax.{where}.{m}" for m in edge)
    assert b in graph[a]                    # the graph sees the package's imports
    assert _find_cycle(graph) is None


def test_data_never_imports_the_cli():
    files = sorted((PKG / "data").rglob("*.py"))
    assert files
    assert _offenders(files, ["singref6d_jax.cli"]) == []
