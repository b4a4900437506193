"""scripts/import_layers.py: the package imports only downwards through its layers, with no cycle."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

SCRIPT = Path(__file__).parents[1] / "scripts" / "import_layers.py"
_spec = importlib.util.spec_from_file_location("import_layers", SCRIPT)
il = importlib.util.module_from_spec(_spec)
sys.modules["import_layers"] = il  # its dataclasses look their module up there
_spec.loader.exec_module(il)


def test_the_package_has_no_upward_import_and_no_cycle():
    run = subprocess.run([sys.executable, str(SCRIPT), "--quiet"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "upward imports: 0" in run.stdout and "module cycles: 0" in run.stdout
    assert "package cycles: 0" in run.stdout


def test_every_module_sits_in_a_layer():
    modules = il.module_names(il.SRC)
    assert "scvla.runfolder.checkpoint_info" in modules and "scvla.cli" in modules
    assert [m for m in modules if il.layer_of(m) is None] == []
    assert il.layer_of("scvla.checkpoint") < il.layer_of("scvla.runfolder.checkpoint_info")  # not a prefix match


def _package(root: Path, files: dict[str, str]) -> Path:
    src = root / "scvla"
    for name, text in files.items():
        path = src / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return src


def test_it_finds_upward_imports_and_cycles_module_level_or_in_functions(tmp_path):
    src = _package(tmp_path, {
        "__init__.py": "",
        "errors.py": "",
        "low/__init__.py": "",
        "low/a.py": "from scvla.high import b\n",  # upward, at module level
        "high/__init__.py": "",
        "high/b.py": "def f():\n    from scvla.low import a\n",  # downward, but closes a cycle
        "high/c.py": "from . import b\nfrom .b import f\nimport scvla.errors\n",  # relative imports resolve
        "stray.py": "",
    })
    layers = [("low", ("scvla", "scvla.errors", "scvla.low")), ("high", ("scvla.high",))]
    modules = il.module_names(src)
    found = il.imports(src)
    assert {(i.source, i.target, i.in_function) for i in found} == {
        ("scvla.low.a", "scvla.high.b", False), ("scvla.high.b", "scvla.low.a", True),
        ("scvla.high.c", "scvla.high.b", False), ("scvla.high.c", "scvla.errors", False)}
    res = il.check(found, modules, layers)
    assert [(i.source, i.target) for i in res.upward] == [("scvla.low.a", "scvla.high.b")]
    assert res.module_cycles == [["scvla.high.b", "scvla.low.a"]]
    assert res.package_cycles == [["scvla.high", "scvla.low"]]
    assert res.unlayered == ["scvla.stray"] and not res.clean
    text = il.report(res, modules, layers)
    assert "upward imports: 1" in text and "low.a:1 -> high.b" in text and "high.b <-> low.a" in text
    assert "IN NO LAYER: scvla.stray" in text and "f: low.a" in text
