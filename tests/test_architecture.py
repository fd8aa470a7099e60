"""The house rules, kept by a test: which package may import which, no private names across modules, and
`tlcbench --help` without the heavy stack (DESIGN.md, "The house")."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGES = {"bench": "tlcbench.bench", "perturbations": "tlcbench.perturbations", "policies": "tlcbench.policies",
            "reports": "tlcbench.reports"}  # fmt: skip
# What each package may import of tlcbench besides itself.
ALLOWED = {
    "tlcbench.bench": {"tlcbench.perturbations", "tlcbench.policies", "tlcbench.reports"},
    "tlcbench.perturbations": set(),
    "tlcbench.policies": set(),
    "tlcbench.reports": {"tlcbench.policies"},  # feature maps run a policy
}


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, module, names) of every tlcbench import in a file, also those inside functions."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tlcbench"):
            found.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names if a.name.startswith("tlcbench")]
    return found


def _modules() -> list[tuple[str, Path]]:
    return [(package, path) for folder, package in PACKAGES.items() for path in sorted((ROOT / folder).rglob("*.py"))]


def _package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_imports_point_one_way() -> None:
    wrong = []
    for package, path in _modules():
        for line, module, _ in _imports(path):
            target = _package_of(module)
            if target != package and target not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not wrong, "imports against DESIGN.md's arrows:\n" + "\n".join(wrong)


CLI = "tlcbench.bench.cli"
TOOLS = "tlcbench.bench.tools"


def _room(module: str) -> str:
    """The room of a module of bench/: the CLI, the tools, or the engine (everything else, suites included)."""
    for room in (CLI, TOOLS):
        if module == room or module.startswith(room + "."):
            return room
    return "engine"


def _own_module(path: Path) -> str:
    dotted = path.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".")
    return f"tlcbench.{dotted.removesuffix('.__init__')}"


# Within bench/: the CLI may import everything, the tools the engine; the engine neither.
ROOM_ALLOWED = {CLI: {CLI, TOOLS, "engine"}, TOOLS: {TOOLS, "engine"}, "engine": {"engine"}}


def test_rooms_of_bench_point_inwards() -> None:
    """Nothing imports the CLI layer, and the engine imports no tool (other packages import nothing of bench/)."""
    wrong = []
    for package, path in _modules():
        own = _own_module(path)
        if package != "tlcbench.bench":
            continue
        for line, module, _ in _imports(path):
            if module.startswith("tlcbench.bench") and _room(module) not in ROOM_ALLOWED[_room(own)]:
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({_room(own)}) imports {module} ({_room(module)})")
    assert not wrong, "imports against the rooms of bench/ (DESIGN.md):\n" + "\n".join(wrong)


def test_no_private_names_cross_modules() -> None:
    wrong = []
    for _, path in _modules():
        own = _own_module(path)
        for line, module, names in _imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and module != own:
                wrong.append(f"{path.relative_to(ROOT)}:{line} imports private {', '.join(private)} of {module}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("heavy", ["torch", "mujoco", "matplotlib", "robosuite", "lerobot"])
def test_help_loads_no_heavy_package(heavy: str) -> None:
    code = f"import sys; from tlcbench.bench.cli import app; sys.exit(int({heavy!r} in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0, f"--help imports {heavy}"
