"""The package's layers: which subpackage may import which, and where rclpy may appear.

Subpackages from the bottom up: ``core`` (the frame path), ``learn`` (data, collection,
training, evaluation), ``ros`` (the node), ``rosbag`` and ``gui`` (beside each other),
``synthetic`` (scenes, demo, simulation), ``cli`` (every command). An import only points down.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "affordance_ros"
FOUNDATION = {"errors", "config"}
ALLOWED = {
    "core": {"core"},
    "learn": {"learn", "core"},
    "ros": {"ros", "learn", "core"},
    "rosbag": {"rosbag", "ros", "learn", "core"},
    "gui": {"gui", "learn", "core"},
    "synthetic": {"synthetic", "rosbag", "ros", "learn", "core"},
    "cli": {"cli", "synthetic", "gui", "rosbag", "ros", "learn", "core"},
}
#: Packages that exist only with a ROS install (or its PyPI wheels).
ROS_PACKAGES = {"rclpy", "rcl_interfaces", "builtin_interfaces", "std_msgs", "std_srvs",
                "sensor_msgs", "geometry_msgs", "diagnostic_msgs", "visualization_msgs"}
#: The modules that may import them: the node's side and the live bag tools.
ROS_USERS = ("ros/", "rosbag/live.py")


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _layer(path: Path) -> str:
    relative = path.relative_to(PACKAGE)
    return relative.parts[0] if len(relative.parts) > 1 else relative.stem


def _imports(path: Path) -> list[tuple[str, int]]:
    """(absolute module below the root or a third-party name, line) of every import."""
    tree = ast.parse(path.read_text(), str(path))
    package = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
                targets = [name] if node.module else [f"{name}.{a.name}" for a in node.names]
            else:
                targets = [node.module or ""]
            found += [(t, node.lineno) for t in targets]
        elif isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
    return found


def test_every_module_is_in_a_layer() -> None:
    layers = {_layer(p) for p in _modules()} - {"__init__"}
    assert layers <= set(ALLOWED) | FOUNDATION, layers - set(ALLOWED) - FOUNDATION


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_point_down_the_layers(path: Path) -> None:
    layer = _layer(path)
    allowed = ALLOWED.get(layer, set()) | FOUNDATION
    for name, line in _imports(path):
        parts = name.split(".")
        if parts[0] == "affordance_ros" and len(parts) > 1:
            assert parts[1] in allowed, f"{path.name}:{line}: {layer} imports {name}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_only_the_ros_side_imports_rclpy(path: Path) -> None:
    relative = path.relative_to(PACKAGE).as_posix()
    if relative.startswith(ROS_USERS):
        return
    for name, line in _imports(path):
        assert name.split(".")[0] not in ROS_PACKAGES, f"{relative}:{line} imports {name}"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_level_imports(path: Path, modules: set[str]) -> set[str]:
    """The package's modules that ``path`` imports when it is imported or type-checked: every
    import outside a function or class (under ``if TYPE_CHECKING:`` too), ``from . import x``
    and ``from .x import y`` alike (``x`` when it is a module, else the package it is in)."""
    package = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]
    found: set[str] = set()
    pending = list(ast.parse(path.read_text(), str(path)).body)
    while pending:
        node = pending.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join([*package[: len(package) - node.level + 1],
                                 *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules
                          else base)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        else:
            pending.extend(child for child in ast.iter_child_nodes(node)
                           if isinstance(child, ast.stmt))
    return found & modules


def _import_cycle() -> list[str]:
    """One circle of module-level imports in the package (empty when there is none)."""
    paths = {_module_name(p): p for p in _modules()}
    graph = {name: sorted(_module_level_imports(path, set(paths)) - {name})
             for name, path in paths.items()}
    state: dict[str, int] = {}   # 1: on the current path, 2: done
    path: list[str] = []

    def visit(name: str) -> list[str]:
        state[name] = 1
        path.append(name)
        for target in graph[name]:
            if state.get(target) == 1:
                return [*path[path.index(target):], target]
            if target not in state and (cycle := visit(target)):
                return cycle
        path.pop()
        state[name] = 2
        return []

    for name in sorted(graph):
        if name not in state and (cycle := visit(name)):
            return cycle
    return []


def test_the_import_graph_reads_both_relative_forms() -> None:
    """``from . import x`` names module x, ``from .x import y`` module x (not a package)."""
    modules = {_module_name(p) for p in _modules()}
    found = _module_level_imports(PACKAGE / "core" / "pipeline.py", modules)
    assert {"affordance_ros.core.collision", "affordance_ros.core.geometry",
            "affordance_ros.config"} <= found
    assert "affordance_ros.core" not in found


def test_no_module_imports_itself_in_a_circle() -> None:
    """No circle of imports anywhere in the tree (a lower room that knows a higher room's
    types, even for type checking only, is no lower room)."""
    cycle = _import_cycle()
    assert not cycle, " -> ".join(cycle)


#: A module longer than this holds more than one job: split it by role (#23).
MAX_MODULE_LINES = 600


def test_no_module_is_over_the_size_of_one_job() -> None:
    long = {str(path.relative_to(PACKAGE)): lines for path in _modules()
            if (lines := len(path.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, f"split by role (over {MAX_MODULE_LINES} lines): {long}"


_BLOCK_ROS = """
import importlib, pkgutil, sys
BLOCKED = {blocked!r}
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is blocked in this test")
sys.meta_path.insert(0, Block())
import affordance_ros
for sub in {subpackages!r}:
    package = importlib.import_module(f"affordance_ros.{{sub}}")
    for info in pkgutil.walk_packages(package.__path__, f"affordance_ros.{{sub}}."):
        if info.name not in {skip!r}:
            importlib.import_module(info.name)
print("imported")
"""


def test_core_learn_and_the_offline_tools_import_without_ros() -> None:
    """What a machine without ROS runs (training, evaluation, replay, the GUIs) imports with
    every ROS package blocked."""
    code = _BLOCK_ROS.format(blocked=sorted(ROS_PACKAGES),
                             subpackages=["core", "learn", "rosbag", "gui", "synthetic"],
                             skip=["affordance_ros.rosbag.live"])
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and "imported" in done.stdout, done.stderr[-2000:]


_HEAVY = """
import sys
{imports}
heavy = sorted(m for m in ("torch", "transformers", "rclpy") if m in sys.modules)
print("heavy: " + ",".join(heavy))
"""


@pytest.mark.parametrize("argv", [["--help"], ["play", "--help"], ["record", "--help"],
                                  ["replay", "--help"], ["bag-reindex", "--help"]])
def test_help_imports_neither_torch_nor_transformers(argv: list[str]) -> None:
    imports = ("from affordance_ros import cli\n"
               f"try:\n    cli.main({argv!r})\nexcept SystemExit:\n    pass")
    done = subprocess.run([sys.executable, "-c", _HEAVY.format(imports=imports)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[-1] == "heavy: ", done.stdout[-500:]


def test_the_cli_module_imports_without_torch() -> None:
    done = subprocess.run([sys.executable, "-c",
                           "import sys, affordance_ros.cli; sys.exit('torch' in sys.modules)"],
                          timeout=120)
    assert done.returncode == 0
