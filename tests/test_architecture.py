"""Who may import whom (docs/architecture.md), checked on the source so that a back-arrow fails CI.

The core is a stack of layers, lowest first.  A module may import its own subpackage and any lower
layer, never a higher one or a sibling of its own layer.  Plugins and controllers are outside the
stack: they see facerig's public names (``from facerig import ...``) and the few modules their job
needs.  Imports inside ``if TYPE_CHECKING:`` blocks are annotations only and are not counted.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Lowest first.  Each entry is a top-level module or subpackage of facerig.
LAYERS: list[tuple[str, ...]] = [
    ("facerig.errors",),
    ("facerig.config", "facerig.wire", "facerig.geom", "facerig.infra"),
    ("facerig.head", "facerig.region_model", "facerig.control", "facerig.sinks"),
    ("facerig.registry",),
    ("facerig.compose", "facerig.render", "facerig.show"),
    ("facerig.capture", "facerig.runtime"),
    ("facerig.models",),
    ("facerig.tools", "facerig.demo"),
    ("facerig.cli",),
]

#: What the plugin packages may import from facerig (prefixes), besides the public ``facerig`` names.
OUTSIDE_RULES = {
    "facerig_plugins": ("facerig.region_model", "facerig.errors"),
    "facerig_controllers": ("facerig.control", "facerig.errors", "facerig.wire"),
}

PACKAGES = {"facerig": ROOT / "facerig", "facerig_plugins": ROOT / "plugins",
            "facerig_controllers": ROOT / "controllers"}


def _module_name(package: str, path: Path) -> str:
    parts = [package, *path.relative_to(PACKAGES[package]).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, imported module) for every import outside ``if TYPE_CHECKING:`` blocks."""
    found: list[tuple[int, str]] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "facerig":  # `from facerig import wire` names a subpackage, else a public name
                for a in node.names:
                    sub = f"facerig.{a.name}"
                    found.append((node.lineno, sub if (ROOT / "facerig" / a.name).exists() else "facerig"))
            else:
                found.append((node.lineno, node.module))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _unit(module: str) -> str | None:
    """The layer entry a facerig module belongs to (``facerig.compose.texblend`` -> ``facerig.compose``)."""
    for layer in LAYERS:
        for unit in layer:
            if module == unit or module.startswith(unit + "."):
                return unit
    return None


def _layer(unit: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if unit in layer)


def _all_modules():
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            yield package, _module_name(package, path), path


def _violations() -> list[str]:
    bad = []
    for package, module, path in _all_modules():
        rel = path.relative_to(ROOT)
        for line, target in _imports(ast.parse(path.read_text(), str(path))):
            top = target.split(".")[0]
            if top not in PACKAGES:
                continue
            where = f"{rel}:{line}: {module} imports {target}"
            if package != "facerig":
                allowed = OUTSIDE_RULES[package]
                if not (target == "facerig" or top == package or target.startswith(allowed)):
                    bad.append(f"{where} (a plugin sees `from facerig import ...` and {', '.join(allowed)})")
                continue
            if top != "facerig":
                bad.append(f"{where} (the core finds plugins through entry points, never by name)")
                continue
            if module in ("facerig", "facerig.__main__") or target == "facerig":
                continue  # the package root re-exports lazily; __main__ is the console entry
            src, dst = _unit(module), _unit(target)
            if src is None or dst is None:
                bad.append(f"{where} (module not placed in a layer: add it to LAYERS in this test)")
            elif src != dst and _layer(dst) >= _layer(src):
                bad.append(f"{where} (layer {_layer(src)} may import only lower layers; {dst} is layer "
                           f"{_layer(dst)})")
    return bad


def test_imports_follow_the_layers():
    bad = _violations()
    assert not bad, "imports against the flow:\n" + "\n".join(bad)


def test_every_core_module_has_a_layer():
    missing = sorted({m for p, m, _ in _all_modules() if p == "facerig" and m not in ("facerig", "facerig.__main__")
                      and _unit(m) is None})
    assert not missing, f"place these in LAYERS: {missing}"


def test_the_check_sees_a_back_arrow(tmp_path, monkeypatch):
    """The rule is not vacuous: a geometry module importing the runtime is reported."""
    bad = tmp_path / "facerig" / "geom"
    bad.mkdir(parents=True)
    (bad / "oops.py").write_text("from facerig.runtime.server import Server\n")
    (tmp_path / "plugins").mkdir()
    (tmp_path / "plugins" / "p.py").write_text("from facerig.compose.texblend import blend\n")
    (tmp_path / "controllers").mkdir()
    monkeypatch.setitem(PACKAGES, "facerig", tmp_path / "facerig")
    monkeypatch.setitem(PACKAGES, "facerig_plugins", tmp_path / "plugins")
    monkeypatch.setitem(PACKAGES, "facerig_controllers", tmp_path / "controllers")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    found = _violations()
    assert any("facerig.geom.oops imports facerig.runtime.server" in v for v in found), found
    assert any("facerig_plugins.p imports facerig.compose.texblend" in v for v in found), found


def test_the_package_root_stays_small():
    top = sorted(p.name for p in (ROOT / "facerig").glob("*.py"))
    assert len(top) <= 8, f"facerig/ has {len(top)} top-level modules: {top}; give new ones a subpackage"


def test_public_names_resolve_and_import_light():
    code = ("import sys, facerig\n"
            "assert 'numpy' not in sys.modules, 'import facerig pulled numpy'\n"
            "missing = sorted(set(facerig._PUBLIC) ^ (set(facerig.__all__) - {'__version__'}))\n"
            "assert not missing, missing\n"
            "for name in facerig._PUBLIC:\n"
            "    assert getattr(facerig, name).__name__ == name, name\n"
            "assert 'torch' not in sys.modules, 'a public base class pulled torch'\n"
            "import facerig.registry\n"
            "from facerig import RegionModel\n"
            "assert RegionModel is facerig.region_model.RegionModel\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stderr


@pytest.mark.parametrize("name", ["NoSuchThing", "_PUBLIC_x"])
def test_unknown_public_names_raise_attribute_error(name):
    import facerig

    with pytest.raises(AttributeError, match=name):
        getattr(facerig, name)
