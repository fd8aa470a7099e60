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


def _is_cli(module: str) -> bool:
    return module.split(".")[-1].startswith("cli")


def test_nothing_imports_the_cli_layer_and_no_private_names_cross_modules() -> None:
    wrong = []
    for _, path in _modules():
        own = f"tlcbench.{path.relative_to(ROOT).with_suffix('').as_posix().replace('/', '.')}"
        for line, module, names in _imports(path):
            where = f"{path.relative_to(ROOT)}:{line}"
            if _is_cli(module) and not _is_cli(own):
                wrong.append(f"{where} imports the CLI module {module}")
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and module != own:
                wrong.append(f"{where} imports private {', '.join(private)} of {module}")
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("heavy", ["torch", "mujoco", "matplotlib", "robosuite", "lerobot"])
def test_help_loads_no_heavy_package(heavy: str) -> None:
    code = f"import sys; from tlcbench.bench.cli import app; sys.exit(int({heavy!r} in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0, f"--help imports {heavy}"
