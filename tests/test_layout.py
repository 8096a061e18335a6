"""The layout's one-way rule (README, Layout): the method (reachcli/method) never imports the running of it
(reachcli/run) or the CLI; the shared modules at the top of reachcli import neither layer."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "reachcli"
SHARED = {"config", "errors", "rng", "schema", "slices"}  # imported by both layers
FRONT = {"__init__", "cli"}  # what a user calls: reachcli.load_value_function, reachcli.SafetyFilter, `reach`
RUNNING = ("reachcli.run", "reachcli.cli")


def imports(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in ``path``, at any depth (in functions, ``TYPE_CHECKING`` blocks and
    ``importlib.import_module("...")`` calls too), as absolute names: ``from reachcli import run`` names
    ``reachcli.run``, a relative import is resolved from the module's package."""
    package = list(path.relative_to(root).parent.parts)
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join([*package[:len(package) - node.level + 1], *([node.module] if node.module else [])]) \
                if node.level else node.module
            found += [(node.lineno, base if a.name == "*" else f"{base}.{a.name}") for a in node.names]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
              in ("import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return sorted(found)


def breaches(path: Path, forbidden: tuple[str, ...], root: Path = ROOT) -> list[str]:
    """``path:line imports name`` for each import of ``path`` inside one of the ``forbidden`` packages."""
    return [f"{path.relative_to(root)}:{line} imports {name}" for line, name in imports(path, root)
            if any(name == f or name.startswith(f + ".") for f in forbidden)]


def test_the_method_never_imports_the_running_layer():
    modules = sorted((PACKAGE / "method").rglob("*.py"))
    assert len(modules) > 10
    found = [b for m in modules for b in breaches(m, RUNNING)]
    assert not found, "the method imports the running layer (pass it in through RunContext instead):\n" + \
        "\n".join(found)


def test_the_shared_modules_import_neither_layer():
    found = [b for name in sorted(SHARED) for b in breaches(PACKAGE / f"{name}.py", ("reachcli.method", *RUNNING))]
    assert not found, "a shared module imports a layer:\n" + "\n".join(found)


def test_every_module_at_the_top_has_its_place():
    """A new module goes into a layer (or is named shared here, importing neither)."""
    top = {p.stem for p in PACKAGE.glob("*.py")}
    assert top == SHARED | FRONT, f"reachcli/ holds {sorted(top - SHARED - FRONT)}: move them to method/ or run/"
    assert {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"} == {"method", "run"}


def test_the_check_sees_every_form_of_import(tmp_path):
    """Each way a method module could reach the running layer is caught, with its line; the method's own imports
    and the shared modules are not."""
    mod = tmp_path / "reachcli" / "method" / "labels" / "x.py"
    mod.parent.mkdir(parents=True)
    mod.write_text("\n".join([
        "from reachcli.run import distributed",
        "import reachcli.run.signals as s",
        "from reachcli import run, config",
        "from reachcli.method import train",
        "def f():",
        "    from reachcli.run.files import atomic_buffer",
        "    from ...run import progress",
        "    from .. import model",
        "    import importlib; importlib.import_module('reachcli.cli')",
        "from reachcli import errors",
    ]) + "\n")
    assert [b.split(":")[1].split()[0] for b in breaches(mod, RUNNING, tmp_path)] == ["1", "2", "3", "6", "7", "9"]
    assert breaches(mod, ("reachcli.run.progress",), tmp_path) == ["reachcli/method/labels/x.py:7 imports "
                                                                   "reachcli.run.progress"]
