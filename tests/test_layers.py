"""The layers of docs/ARCHITECTURE.md "Layers", enforced: which part of the package may import which.

Every `import imloc...` in the source, at module level or inside a function, is checked against LAYERS and
ALLOWED; a second test imports the whole device part in a fresh interpreter and checks that nothing from the
layers above it got loaded on the way.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"core": "imloc.core", "maps": "imloc.maps", "runtime": "imloc.runtime", "export": "imloc.export",
           "tools": "imloc.tools"}

# module prefix -> layer; the longest prefix wins
LAYERS = {
    "imloc.core": "core",  # errors, camera geometry, configs, pool policy, atomic writes, JSON
    "imloc.runtime": "device",  # what a drone ships: the map reader, localizer, matching, sessions, pose
    "imloc.maps": "build",  # map packing: builder, depth, descriptors, dataset readers, writer, encoders
    "imloc.export": "export",  # torch -> ONNX; parity runs the device's sessions
    "imloc.tools": "workstation",  # CLI, benchmarks, baselines, evaluation, the synthetic scene
}
ALLOWED = {
    "core": {"core"},
    "device": {"core", "device"},
    "build": {"core", "device", "build"},
    "export": {"core", "device", "export"},
    "workstation": {"core", "device", "build", "export", "workstation"},
}
# Old paths kept for files the lead is rewriting: they import these until their next change (issue 24).
LEAD_SHIMS = {"imloc.maps.container": "runtime/localizer.py", "imloc.maps.exif": "runtime/images.py"}


def layer_of(module: str) -> str:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len, default=None)
    if best is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS")
    return LAYERS[best]


def source_modules() -> dict[str, Path]:
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((package, *parts)).removesuffix(".__init__")
            out[name] = path
    return out


def imported_modules(module: str, path: Path) -> set[str]:
    """Every imloc module `path` imports (relative imports resolved; `from pkg import name` counts as pkg.name
    when that is a module, else pkg)."""
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rsplit(".", 1)[0]
    known = source_modules()
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("imloc"))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            if not base.startswith("imloc"):
                continue
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    return found


def test_every_module_is_in_a_layer():
    for module in source_modules():
        layer_of(module)


def test_imports_follow_the_layers():
    bad = []
    for module, path in source_modules().items():
        own = layer_of(module)
        for target in sorted(imported_modules(module, path)):
            if target in ("imloc",) or target in LEAD_SHIMS:
                continue
            if layer_of(target) not in ALLOWED[own]:
                bad.append(f"{path.relative_to(ROOT)}: {own} imports {target} ({layer_of(target)})")
    assert not bad, "imports across the layers of docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_the_layer_check_sees_function_level_and_relative_imports(tmp_path):
    """The checker itself: a lazy import inside a function and a relative import are both found."""
    src = tmp_path / "mod.py"
    src.write_text("from . import lifting\n\ndef f():\n    from imloc.tools.cli import main\n    return main\n")
    found = imported_modules("imloc.runtime.fake", src)
    assert "imloc.runtime.lifting" in found and "imloc.tools.cli" in found
    assert layer_of("imloc.maps.depth.pipeline") == "build" and layer_of("imloc.runtime.mapfile.reader") == "device"


DEVICE_IMPORT = """
import importlib, pkgutil, sys
import imloc.runtime
for info in pkgutil.walk_packages(imloc.runtime.__path__, "imloc.runtime."):
    importlib.import_module(info.name)
loaded = sorted(m for m in sys.modules if m.startswith("imloc."))
print("\\n".join(loaded))
"""


@pytest.mark.parametrize("forbidden", ["imloc.maps.depth", "imloc.maps.builder", "imloc.maps.writer", "imloc.export",
                                       "imloc.tools"])
def test_the_device_part_loads_nothing_from_above(forbidden):
    out = subprocess.run([sys.executable, "-c", DEVICE_IMPORT], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    loaded = out.stdout.split()
    assert "imloc.runtime.localizer" in loaded
    assert not [m for m in loaded if m == forbidden or m.startswith(forbidden + ".")]
