"""The layering README.md's "What is where" promises, checked on the code itself: every ``import`` and
``from ... import`` anywhere in a module (at its top, inside functions and methods, under ``if
TYPE_CHECKING``) and every ``importlib.import_module("...")`` / ``__import__("...")`` with a literal name.
Lazy imports count: a cycle held together by imports inside functions is still a cycle (issue 16).

- ``dashboards`` reads runs and artifacts: it never imports ``grasping``.
- ``grasping`` is the science, a library: it never imports ``ray``, ``mlflow`` or the platform ``ablations``.
- ``rates`` (the statistics both share) imports none of the project's packages, nor ray, mlflow or torch.
- The platform core ``ablations`` imports neither ``grasping``, ``dashboards`` nor the cell package
  ``cellbook``, which depends on the core one way.
- ``cellbook`` (the robot cell service) imports neither ``grasping`` nor ``dashboards``: its cell object
  comes from the factory its configuration names (``cell_factory``, a string), and a booked job's step by
  its study file's import path, so the science is named only in configuration.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = {
    "grasping": REPO / "grasping",
    "dashboards": REPO / "dashboards",
    "rates": REPO / "platform" / "rates",
    "ablations": REPO / "platform" / "ablations",
    "cellbook": REPO / "platform" / "cellbook",
}

FORBIDDEN = {
    "dashboards": {"grasping", "cellbook"},
    "grasping": {"ray", "mlflow", "ablations", "cellbook"},
    "rates": {"grasping", "dashboards", "ablations", "cellbook", "ray", "mlflow", "torch"},
    "ablations": {"grasping", "dashboards", "cellbook"},
    "cellbook": {"grasping", "dashboards"},
}


def modules(package: str) -> Iterator[tuple[str, Path]]:
    root = ROOTS[package]
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        dotted = ".".join((package, *parts))
        yield dotted.removesuffix(".__init__"), path


def imported_names(path: Path, module: str) -> set[str]:
    """Every module name ``path`` imports anywhere, absolute (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                names.add(".".join([*base, *([node.module] if node.module else [])]))
            else:
                names.add(node.module or "")
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else ""
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                names.add(node.args[0].value)
    return names


def crossings(package: str) -> dict[str, set[str]]:
    """Module -> the forbidden top-level packages it imports."""
    out: dict[str, set[str]] = {}
    for module, path in modules(package):
        found = {name.split(".")[0] for name in imported_names(path, module)} & FORBIDDEN[package]
        if found:
            out[module] = found
    return out


def test_the_checker_sees_imports_inside_functions_and_by_name(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text(
        "import os\n\ndef f():\n    from grasping.policy import GraspPolicy\n"
        "    import importlib\n    importlib.import_module('mlflow.tracking')\n"
        "    from . import sibling\n"
    )
    assert imported_names(source, "pkg.probe") == {"os", "grasping.policy", "importlib", "mlflow.tracking", "pkg"}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_keeps_its_boundary(package):
    assert crossings(package) == {}, f"{package} imports what it must not: {crossings(package)}"


def test_the_report_and_the_step_name_the_same_maps_file():
    """The report reads the file the maps step writes; it cannot import the step's constant, so the two
    spellings are compared here."""
    from dashboards import affordance
    from grasping import affordance_maps

    assert affordance.MAPS_FILE == affordance_maps.MAPS_FILE
    assert affordance.MAPS_STEP == f"grasping.studies:{affordance_maps.affordance_maps.__name__}"


def test_command_groups_plug_in_through_entry_points():
    """``ablations report`` and ``ablations cell`` come from the installed ``ablations.commands`` entry
    points (pyproject.toml), not from a list of modules in the platform."""
    from importlib.metadata import entry_points

    from ablations.cli import COMMAND_GROUP, build_parser

    points = {p.name: p.value for p in entry_points(group=COMMAND_GROUP)}
    assert points == {"report": "dashboards.cli:register", "cell": "cellbook.cli_cell:register"}
    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    assert {"sweep", "runs", "ui", "replay", "report", "cell"} <= set(commands)
