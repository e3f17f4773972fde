"""`imloc.maps` and `imloc.runtime` must import and work with torch absent."""

import subprocess
import sys

BLOCK_TORCH = """
import importlib, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
sys.meta_path.insert(0, Block())
import pkgutil
import imloc.maps, imloc.runtime
for pkg in (imloc.maps, imloc.runtime):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        importlib.import_module(info.name)
assert "torch" not in sys.modules
print("ok")
"""


def test_maps_and_runtime_import_without_torch():
    out = subprocess.run([sys.executable, "-c", BLOCK_TORCH], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_namespace_only():
    """Nothing called `runtime`, `tools`, `maps` or `export` is importable bare from site-packages."""
    code = (
        "import importlib.util, sys, os; sys.path = [p for p in sys.path if p not in ('', os.getcwd())]; "
        "print([m for m in ('runtime', 'tools', 'maps', 'export') if importlib.util.find_spec(m)])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
