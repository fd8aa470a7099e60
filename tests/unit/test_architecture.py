"""The house rules, kept by a test (docs/architecture.md): which room may import which, the engine's seam with the
suites, no private names across modules, errors mapped to exit codes in one place, capabilities checked by type
(never probed by name) in the engine, and `tlcbench --help` without the heavy stack."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
FOLDERS = ("bench", "perturbations", "policies", "reports")

CORE = "tlcbench.bench.core"
ENGINE = "tlcbench.bench.engine"
SUITES = "tlcbench.bench.suites"
SERVING = "tlcbench.bench.serving"
INTEGRATIONS = "tlcbench.bench.integrations"
TOOLS = "tlcbench.bench.tools"
CLI = "tlcbench.bench.cli"
PERTURBATIONS = "tlcbench.perturbations"
POLICIES = "tlcbench.policies"
REPORTS = "tlcbench.reports"
ROOMS = (CORE, ENGINE, SUITES, SERVING, INTEGRATIONS, TOOLS, CLI, PERTURBATIONS, POLICIES, REPORTS)

# What each room may import of tlcbench besides itself. The engine and the suites meet at two modules only: the
# engine knows suites through their contract (suites.protocol), and a suite plans its episodes with the engine's
# spec types (engine.episodes); neither imports anything else of the other.
ALLOWED = {
    CORE: set(),
    PERTURBATIONS: {CORE},
    POLICIES: {CORE},
    REPORTS: {CORE},
    SUITES: {CORE, PERTURBATIONS, POLICIES, f"{ENGINE}.episodes"},
    ENGINE: {CORE, PERTURBATIONS, POLICIES, f"{SUITES}.protocol"},
    SERVING: {CORE, POLICIES, ENGINE},
    INTEGRATIONS: {CORE, POLICIES, PERTURBATIONS, ENGINE, f"{SUITES}.protocol"},
    TOOLS: {CORE, PERTURBATIONS, POLICIES, REPORTS, ENGINE, SUITES, SERVING},
    CLI: {CORE, PERTURBATIONS, POLICIES, REPORTS, ENGINE, SUITES, SERVING, INTEGRATIONS, TOOLS},
}
# Capabilities are protocols (policies.base, suites.protocol, engine.executors) checked with isinstance; these are
# the names of their members, which no module of the engine may look up by name.
CAPABILITIES = {
    "batches", "begin_episode", "act_batch", "end_episode", "episode_needs_frame", "server", "server_time",
    "takes_url", "render_size", "image_shape", "official", "plan", "select", "run_fields", "default_episodes",
    "episode_perturbation", "base_part", "scene_key", "cameras", "fixture_streams", "request_drain",
    "movable_objects", "pixel_keys", "selectable", "graded", "version",
}  # fmt: skip


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    """(line, module, names) of every tlcbench import in a file, also those inside functions."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tlcbench"):
            names = [a.name for a in node.names]
            if node.module in ROOMS or node.module in ("tlcbench", "tlcbench.bench"):  # `from room import module`
                found += [(node.lineno, f"{node.module}.{name}", []) for name in names]
            else:
                found.append((node.lineno, node.module, names))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names if a.name.startswith("tlcbench")]
    return found


def _modules() -> list[Path]:
    return [path for folder in FOLDERS for path in sorted((ROOT / folder).rglob("*.py"))]


def _own_module(path: Path) -> str:
    dotted = path.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".")
    return f"tlcbench.{dotted.removesuffix('.__init__')}"


def _room(module: str) -> str | None:
    return next((room for room in ROOMS if module == room or module.startswith(room + ".")), None)


def _allowed(own_room: str, module: str) -> bool:
    target = _room(module)
    if target == own_room:
        return True
    return any(module == allowed or module.startswith(allowed + ".") for allowed in ALLOWED[own_room])


def test_every_module_is_in_a_room() -> None:
    homeless = [str(p.relative_to(ROOT)) for p in _modules() if _room(_own_module(p)) is None]
    homeless = [h for h in homeless if h != "bench/__init__.py"]
    assert not homeless, f"modules outside the rooms of docs/architecture.md: {homeless}"


def test_imports_point_one_way() -> None:
    wrong = []
    for path in _modules():
        own = _room(_own_module(path))
        if own is None:
            continue
        for line, module, _ in _imports(path):
            if not _allowed(own, module):
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({own}) imports {module}")
    assert not wrong, "imports against docs/architecture.md's arrows:\n" + "\n".join(wrong)


def test_the_rules_themselves_keep_the_engine_free_of_suites_and_the_cli() -> None:
    """The engine imports nothing of a particular suite and nothing of the CLI; reports neither engine nor
    policies; nothing but the CLI imports the CLI."""
    assert not _allowed(ENGINE, f"{SUITES}.libero_plus") and not _allowed(ENGINE, f"{CLI}.run")
    assert not _allowed(REPORTS, f"{ENGINE}.store") and not _allowed(REPORTS, f"{POLICIES}.base")
    assert [room for room, allowed in ALLOWED.items() if CLI in allowed] == []


def test_no_private_names_cross_modules() -> None:
    wrong = []
    for path in _modules():
        own = _own_module(path)
        for line, module, names in _imports(path):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private and module != own:
                wrong.append(f"{path.relative_to(ROOT)}:{line} imports private {', '.join(private)} of {module}")
    assert not wrong, "\n".join(wrong)


def _calls(path: Path) -> list[ast.Call]:
    return [node for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Call)]


def test_the_engine_probes_no_capability_by_name() -> None:
    wrong = []
    for path in sorted((ROOT / "bench" / "engine").rglob("*.py")):
        for call in _calls(path):
            named = isinstance(call.func, ast.Name) and call.func.id in ("getattr", "hasattr")
            name = call.args[1].value if len(call.args) >= 2 and isinstance(call.args[1], ast.Constant) else None
            if named and name in CAPABILITIES:
                wrong.append(f"{path.relative_to(ROOT)}:{call.lineno} probes {name!r}")
    assert not wrong, "capability probes by name (check the protocol with isinstance):\n" + "\n".join(wrong)


def test_errors_become_exit_codes_in_one_place() -> None:
    """No `typer.Exit(code)` but the one mapping of `bench/cli/__init__.py` (and `--version`'s plain exit)."""
    wrong = []
    for path in _modules():
        for call in _calls(path):
            func = call.func
            coded = isinstance(func, ast.Attribute) and func.attr == "Exit" and (call.args or call.keywords)
            if coded and path != ROOT / "bench" / "cli" / "__init__.py":
                wrong.append(f"{path.relative_to(ROOT)}:{call.lineno}")
    assert not wrong, "exit codes outside the CLI's one mapping:\n" + "\n".join(wrong)


# Defaults with one home (bench/core/vocab.py): the trained camera side and the levels (50 is also a repeat count,
# so the init states' constant is not told apart by its value).
DECLARED_ONCE = {224: "TRAINED_IMAGE_SIZE", "1-5": "DEFAULT_LEVELS"}


def test_shared_defaults_are_declared_once() -> None:
    """No function takes 224 or "1-5" as a literal default: it names bench.core.vocab's constant."""
    wrong = []
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                defaults = [*node.args.defaults, *(d for d in node.args.kw_defaults if d is not None)]
                for default in defaults:
                    value = default.value if isinstance(default, ast.Constant) else None
                    if isinstance(value, int | str) and not isinstance(value, bool) and value in DECLARED_ONCE:
                        name = DECLARED_ONCE[value]
                        wrong.append(f"{path.relative_to(ROOT)}:{default.lineno} {node.name}(... = {value!r}): {name}")
    assert not wrong, "literal defaults that bench/core/vocab.py declares:\n" + "\n".join(wrong)


@pytest.mark.parametrize("heavy", ["torch", "mujoco", "matplotlib", "robosuite", "lerobot"])
def test_help_loads_no_heavy_package(heavy: str) -> None:
    code = f"import sys; from tlcbench.bench.cli import app; sys.exit(int({heavy!r} in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0, f"--help imports {heavy}"
