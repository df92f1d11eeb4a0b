"""Imports point down (docs: cli → batch → stages → priors, world, render, fields, geometry →
formats → errors): checked on the source of every module, without importing any."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "m3d"
ABOVE_FORMATS = ("stages", "priors", "world", "render", "fields", "geometry", "batch", "cli")


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module `path` imports, at any depth (function bodies included), absolute."""
    package = _name(path) if path.name == "__init__.py" else _name(path).rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def _within(name: str, layer: str) -> bool:
    return name == f"m3d.{layer}" or name.startswith(f"m3d.{layer}.")


def _offenders(sources: str | None, forbidden: tuple[str, ...]) -> list[str]:
    """`module imports name` for each import of a `forbidden` layer by a module of `sources`
    (None: every module outside m3d.cli and m3d.__main__)."""
    found = []
    for path in _modules():
        module = _name(path)
        if sources is None:
            if _within(module, "cli") or module == "m3d.__main__":
                continue
        elif not _within(module, sources):
            continue
        for name in sorted(_imports(path)):
            if any(_within(name, layer) for layer in forbidden):
                found.append(f"{module} imports {name}")
    return found


def test_the_walk_sees_imports_inside_functions():
    imports = _imports(PACKAGE / "cli" / "render.py")
    assert "click" in imports and any(_within(name, "stages") for name in imports)


def _decorators(path: Path) -> set[str]:
    """The names of the decorators of the module's functions (`command` for @click.command)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.FunctionDef):
            for decorator in node.decorator_list:
                call = decorator.func if isinstance(decorator, ast.Call) else decorator
                found.add(call.attr if isinstance(call, ast.Attribute) else getattr(call, "id", ""))
    return found


def test_no_command_module_imports_another():
    """A command module imports the shared command-line machinery and the library, never
    another command; only a group (m3d, m3d prior, m3d batch) imports the commands it adds."""
    modules = sorted((PACKAGE / "cli").glob("*.py"))
    commands = {_name(p) for p in modules if _decorators(p) & {"command", "group"}}
    found = []
    for path in modules:
        if "group" in _decorators(path):
            continue
        found += [f"{_name(path)} imports {name}" for name in _imports(path) if name in commands]
    assert commands and found == []


def test_nothing_outside_the_commands_imports_them():
    assert _offenders(None, ("cli",)) == []


@pytest.mark.parametrize(
    ("layer", "forbidden"),
    [
        ("formats", ABOVE_FORMATS),
        ("stages", ("cli", "batch")),
        ("geometry", ("cli", "batch", "stages", "render")),
        ("batch", ("cli",)),
        ("render", ("cli", "batch", "stages")),
        ("fields", ("cli", "batch", "stages")),
        ("world", ("cli", "batch", "stages")),
        ("priors", ("cli", "batch", "stages")),
    ],
)
def test_layers_import_only_below_them(layer, forbidden):
    assert _offenders(layer, forbidden) == []
