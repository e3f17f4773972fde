"""The layers of docs/ARCHITECTURE.md "Layers", enforced from the table there (the one place they are written).

Every import in the source counts: module level or inside a function, `import_module` / `__import__` with a literal
or an f-string name (an f-string stands for every module under its literal prefix), and registry strings
`"imloc.module:ATTR"`. imloc imports must go to a layer the table allows; third-party imports must be listed for
the layer (optional ones only inside functions); and the module graph has no cycle, lazy imports included.
A fresh interpreter that imports the whole device layer loads nothing from above it.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"core": "imloc.core", "maps": "imloc.maps", "runtime": "imloc.runtime", "export": "imloc.export",
           "tools": "imloc.tools"}
STDLIB = set(sys.stdlib_module_names) | {"__future__"}
REGISTRY_STRING = re.compile(r"^(imloc(?:\.\w+)+):\w+$")

# Dynamic imports whose name no static reading can know, each with the reason it is safe.
UNRESOLVED_OK = {
    "imloc.tools.cmd_plot": "PLOT_MODULES, an (empty) extension list of workstation plot modules",
    "imloc.export.registry": "the module of a MODELS entry, whose 'module:SPEC' strings count as imports",
    "imloc.runtime.search": "the optional index library (faiss or usearch), listed for the device layer",
}


# ----------------------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class Layer:
    name: str
    packages: tuple[str, ...]
    may_import: frozenset[str]  # layer names, or {"*"}
    third_party: frozenset[str]  # top-level import names, or {"*"}
    optional: frozenset[str]  # third-party imported inside functions only


def _names(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


@cache
def layers() -> dict[str, Layer]:
    """The table under `<!-- layers-table -->` in docs/ARCHITECTURE.md, by layer name."""
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    rows = text.split("<!-- layers-table", 1)[1].split("\n\n", 1)[0].splitlines()[1:]
    out = {}
    for row in rows[2:]:  # the header and the |---| line
        name, packages, may, third, optional, _why = (c.strip() for c in row.strip().strip("|").split("|"))
        out[name] = Layer(name, tuple(_names(packages)), frozenset(_names(may)), frozenset(_names(third)),
                          frozenset(_names(optional)))
    return out


def layer_of(module: str) -> str:
    """The layer whose package is the longest prefix of `module`."""
    owners = [(len(p), layer.name) for layer in layers().values() for p in layer.packages
              if module == p or module.startswith(p + ".")]
    if not owners:
        raise AssertionError(f"{module} is in no layer of docs/ARCHITECTURE.md")
    return max(owners)[1]


# ----------------------------------------------------------------------------------------- the imports


@cache
def source_modules() -> dict[str, Path]:
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            out[".".join((package, *parts)).removesuffix(".__init__")] = path
    return out


@dataclass
class Imports:
    imloc: set[str] = field(default_factory=set)  # imloc modules (a `from pkg import name` is pkg.name if a module)
    third_party: dict[str, bool] = field(default_factory=dict)  # top-level name -> imported at module level
    unresolved: list[str] = field(default_factory=list)  # dynamic imports of a computed name


def _resolve(name: str, known: dict) -> str:
    return name if name in known else name.rsplit(".", 1)[0] if name.rsplit(".", 1)[0] in known else name


def _dynamic_target(call: ast.Call) -> tuple[str, bool] | None:
    """(name or f-string prefix, is_prefix) of an import_module / __import__ call, None for other calls."""
    func = call.func
    fname = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
    if fname not in ("import_module", "__import__") or not call.args:
        return None
    arg = call.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value, False
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        return arg.values[0].value.rstrip("."), True
    if isinstance(arg, ast.IfExp):  # "a" if cond else name: each constant branch, the rest unresolved
        consts = [v.value for v in (arg.body, arg.orelse) if isinstance(v, ast.Constant)]
        return (consts[0], False) if consts else ("", False)
    return "", False


def imports_of(module: str, path: Path, source: str | None = None) -> Imports:
    known = source_modules()
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    found = Imports()

    def third(name: str, top_level: bool) -> None:
        root = name.split(".")[0]
        if root and root not in STDLIB and root != "imloc":
            found.third_party[root] = found.third_party.get(root, False) or top_level

    def visit(node: ast.AST, top_level: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = top_level and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    (found.imloc.add(_resolve(a.name, known)) if a.name.startswith("imloc") else third(a.name, inner))
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                if base.startswith("imloc"):
                    found.imloc.update(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                                       for a in child.names)
                else:
                    third(base, inner)
            elif isinstance(child, ast.Call) and (target := _dynamic_target(child)) is not None:
                name, is_prefix = target
                if not name:
                    found.unresolved.append(ast.unparse(child))
                elif name.startswith("imloc"):
                    found.imloc.update(m for m in known if m == name or (is_prefix and m.startswith(name + ".")))
                else:
                    third(name, False)
            elif isinstance(child, ast.Constant) and isinstance(child.value, str):
                if m := REGISTRY_STRING.match(child.value):
                    found.imloc.add(m.group(1))
            visit(child, inner)

    visit(ast.parse(source if source is not None else path.read_text()), True)
    found.imloc.discard("imloc")
    return found


@cache
def all_imports() -> dict[str, Imports]:
    return {m: imports_of(m, p) for m, p in source_modules().items()}


def rel(module: str) -> str:
    return str(source_modules()[module].relative_to(ROOT))


# ----------------------------------------------------------------------------------------- the checks


def test_the_table_covers_every_module_and_names_real_layers():
    table = layers()
    assert set(table) == {"core", "device", "build", "export", "workstation"}
    for layer in table.values():
        assert layer.may_import <= set(table) | {"*"}, layer
        assert layer.name in layer.may_import or "*" in layer.may_import, f"{layer.name} may not import itself"
    for module in source_modules():
        layer_of(module)


def test_imports_follow_the_layers():
    bad = []
    for module, imports in all_imports().items():
        own = layers()[layer_of(module)]
        for target in sorted(imports.imloc):
            if "*" not in own.may_import and layer_of(target) not in own.may_import:
                bad.append(f"{rel(module)}: {own.name} imports {target} ({layer_of(target)})")
    assert not bad, "imports across the layers of docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_third_party_imports_per_layer():
    bad = []
    for module, imports in all_imports().items():
        own = layers()[layer_of(module)]
        if "*" in own.third_party:
            continue
        for name, top_level in sorted(imports.third_party.items()):
            if name in own.optional and not top_level:
                continue
            if name not in own.third_party:
                where = "at module level" if name in own.optional else "(not listed for the layer)"
                bad.append(f"{rel(module)}: {own.name} imports {name} {where}")
    assert not bad, "third-party imports the table of docs/ARCHITECTURE.md does not allow:\n" + "\n".join(bad)


def test_dynamic_imports_are_resolved_or_reviewed():
    unknown = {m: i.unresolved for m, i in all_imports().items() if i.unresolved and m not in UNRESOLVED_OK}
    assert not unknown, f"dynamic imports of computed names (resolve them or add a reason to UNRESOLVED_OK): {unknown}"


def import_graph() -> dict[str, set[str]]:
    """module -> the imloc modules importing it runs: its imports, and for an import from outside a package, the
    package's `__init__` on the way (Python runs it first; siblings inside a package do not trigger it)."""
    known = set(source_modules())
    graph = {}
    for module, imports in all_imports().items():
        targets = set()
        for target in imports.imloc & known:
            parts = target.split(".")
            targets.add(target)
            for k in range(2, len(parts)):
                package = ".".join(parts[:k])
                if package in known and not module.startswith(package + ".") and module != package:
                    targets.add(package)
        graph[module] = targets - {module}
    return graph


def import_cycles() -> list[list[str]]:
    """Strongly connected sets of more than one module in the import graph (Tarjan), sorted."""
    graph = {m: sorted(t) for m, t in import_graph().items()}
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def strongconnect(v: str) -> None:  # recursive: the graph's depth is far below the recursion limit
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                out.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return sorted(out)


def test_no_import_cycle_at_all():
    """Not even through lazy (function-level) imports: the rig and stream drivers take the Localizer's stages
    (`runtime.stages.Stages`) and import nothing of it."""
    assert import_cycles() == []


def _private_names(tree: ast.AST) -> set[str]:
    """Private names a module defines: functions and methods, module-level names, `self._x` attributes."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
    return {n for n in out if n.startswith("_") and not n.startswith("__")}


def private_cross_module_uses(sources: dict[str, str]) -> list[str]:
    """`x._name` (x not self, cls or super()) in one module where `_name` is private to another module of ours:
    another module's internals, which a public stage or function should give instead."""
    trees = {m: ast.parse(src) for m, src in sources.items()}
    defined = {m: _private_names(t) for m, t in trees.items()}
    ours = set().union(*defined.values())
    bad = []
    for m, tree in trees.items():
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and node.attr in ours and node.attr not in defined[m]):
                continue
            base = node.value
            if isinstance(base, ast.Name) and base.id in ("self", "cls") or (
                    isinstance(base, ast.Call) and isinstance(base.func, ast.Name) and base.func.id == "super"):
                continue
            bad.append(f"{m}:{node.lineno}: {ast.unparse(node)}")
    return bad


def test_no_module_reaches_into_another_modules_privates():
    bad = private_cross_module_uses({m: p.read_text() for m, p in source_modules().items()})
    assert not bad, "private names of another module used:\n" + "\n".join(bad)


def test_the_private_checker_sees_a_cross_module_private():
    sources = {"a": "class L:\n    def _lift(self):\n        return self._x\n",
               "b": "def f(loc):\n    return loc._lift()\n",
               "c": "class W:\n    def _keep(self): ...\n\ndef g(w):\n    return w._keep()\n"}
    assert private_cross_module_uses(sources) == ["b:2: loc._lift"]


def test_the_checker_sees_lazy_dynamic_relative_and_registry_imports(tmp_path):
    """The checker itself: a relative import, a lazy import, importlib with a literal and with an f-string, a
    registry string and a lazy third-party import are all found; a computed name is reported."""
    src = tmp_path / "mod.py"
    src.write_text(
        "import importlib\nfrom . import lifting\nREG = {'x': 'imloc.export.models.xfeat:SPEC'}\n\n"
        "def f(name):\n    from imloc.tools.cli import main\n    import torch\n"
        "    importlib.import_module('imloc.maps.builder')\n    __import__(f'imloc.runtime.pose.{name}')\n"
        "    return importlib.import_module(name)\n"
    )
    found = imports_of("imloc.runtime.fake", src)
    assert {"imloc.runtime.lifting", "imloc.tools.cli", "imloc.maps.builder", "imloc.export.models.xfeat",
            "imloc.runtime.pose.ransac"} <= found.imloc
    assert found.third_party == {"torch": False} and found.unresolved == ["importlib.import_module(name)"]
    assert layer_of("imloc.maps.depth.pipeline") == "build" and layer_of("imloc.runtime.mapfile.reader") == "device"


def test_the_cycle_finder_finds_a_lazy_cycle(monkeypatch):
    """A cycle made only of function-level imports is found (and so would be one the tests above missed)."""
    fake = {"imloc.core.a": Imports(imloc={"imloc.core.b"}), "imloc.core.b": Imports(imloc={"imloc.core.a"}),
            "imloc.core.c": Imports(imloc={"imloc.core.a"})}
    monkeypatch.setattr(sys.modules[__name__], "all_imports", lambda: fake)
    monkeypatch.setattr(sys.modules[__name__], "source_modules", lambda: dict.fromkeys(fake, ROOT / "x.py"))
    assert import_cycles() == [["imloc.core.a", "imloc.core.b"]]


DEVICE_IMPORT = """
import importlib, pkgutil, sys
import imloc.runtime
for info in pkgutil.walk_packages(imloc.runtime.__path__, "imloc.runtime."):
    importlib.import_module(info.name)
print("\\n".join(sorted(sys.modules)))
"""


@pytest.fixture(scope="module")
def device_loaded() -> list[str]:
    out = subprocess.run([sys.executable, "-c", DEVICE_IMPORT], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.parametrize("forbidden", ["imloc.maps.depth", "imloc.maps.builder", "imloc.maps.writer",
                                       "imloc.export", "imloc.tools", "torch", "pycolmap", "matplotlib", "tqdm"])
def test_the_device_layer_loads_nothing_from_above(device_loaded, forbidden):
    assert "imloc.runtime.localizer" in device_loaded
    assert not [m for m in device_loaded if m == forbidden or m.startswith(forbidden + ".")]


MAX_FUNCTION_LINES = 80  # issue 24: small functions with one job


def test_product_functions_are_at_most_80_lines():
    long = []
    for folder in ("core", "runtime", "maps", "export", "tools"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > MAX_FUNCTION_LINES:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, long
