"""The manual: it builds strictly, a broken link fails the build, its CLI page is what `--help` says, and every
`tlcbench` command the README or the manual shows in a shell block names a command and options that exist.

A newcomer copies the commands of the README and the manual as they are: a renamed option must fail here, with
the file and line to fix, before it fails for them.
"""

from __future__ import annotations

import difflib
import functools
import importlib.util
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import markdown
import pytest
import typer

from tlcbench.bench.cli import app

ROOT = Path(__file__).parents[2]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
SHELL_BLOCKS = {"bash", "sh", "shell", "console"}
SEPARATORS = {"|", "||", "&&", ";", "&"}  # a second command on the line
REDIRECTS = {">", ">>", "<", "2>"}


def _mkdocs_build(config: Path, site: Path) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(config)]
    return subprocess.run([*command, "--site-dir", str(site)], capture_output=True, text=True, timeout=120)


def _copy_of_the_manual(tmp_path: Path) -> Path:
    shutil.copy(ROOT / "mkdocs.yml", tmp_path / "mkdocs.yml")
    shutil.copytree(DOCS, tmp_path / "docs")
    return tmp_path / "mkdocs.yml"


# -- Building the site --


def test_the_manual_builds_strictly_with_no_warning(tmp_path: Path) -> None:
    built = _mkdocs_build(ROOT / "mkdocs.yml", tmp_path / "site")
    output = built.stdout + built.stderr
    assert built.returncode == 0 and "WARNING" not in output, output
    assert (tmp_path / "site" / "liberoplus.html").is_file() and (tmp_path / "site" / "cli.html").is_file()


def test_a_link_to_a_missing_page_fails_the_build(tmp_path: Path) -> None:
    config = _copy_of_the_manual(tmp_path)
    page = tmp_path / "docs" / "running.md"
    page.write_text(page.read_text() + "\nSee [the results format](results-format-that-does-not-exist.md).\n")
    built = _mkdocs_build(config, tmp_path / "site")
    assert built.returncode != 0
    assert "results-format-that-does-not-exist.md" in built.stdout + built.stderr


def test_a_missing_anchor_and_a_page_left_out_of_the_nav_fail_the_build(tmp_path: Path) -> None:
    config = _copy_of_the_manual(tmp_path)
    page = tmp_path / "docs" / "scale.md"
    page.write_text(page.read_text() + "\nSee [retries](running.md#a-section-that-does-not-exist).\n")
    (tmp_path / "docs" / "orphan-page.md").write_text("# A page nobody listed\n")
    built = _mkdocs_build(config, tmp_path / "site")
    output = built.stdout + built.stderr
    assert built.returncode != 0
    assert "a-section-that-does-not-exist" in output and "orphan-page.md" in output, output


# -- The CLI reference page --


def _cli_reference() -> ModuleType:
    spec = importlib.util.spec_from_file_location("cli_reference", ROOT / "scripts" / "cli_reference.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cli_reference_page_says_what_help_says() -> None:
    reference = _cli_reference()
    committed, generated = (DOCS / "cli.md").read_text(), reference.render()
    if committed != generated:
        diff = difflib.unified_diff(
            committed.splitlines(), generated.splitlines(), "docs/cli.md", "--help now", lineterm="", n=1
        )
        pytest.fail(
            f"docs/cli.md differs from the CLI's --help texts; regenerate it with `{reference.REGENERATE}`:\n"
            + "\n".join(list(diff)[:40]),
            pytrace=False,
        )


def test_no_help_text_loses_words_to_rich_markup() -> None:
    # `--help` is rendered by rich, which takes "[default: 5]" for a markup tag and prints nothing of it.
    def helps(command: Any, path: str) -> list[tuple[str, str]]:
        found = [(path, command.help or "")] + [
            (f"{path} {p.name}", getattr(p, "help", None) or "") for p in command.params
        ]
        for name, sub in getattr(command, "commands", {}).items():
            found += helps(sub, f"{path} {name}")
        return found

    eaten = [f"{where}: {text!r}" for where, text in helps(typer.main.get_command(app), "tlcbench")
             if re.search(r"(?<!\\)\[[a-z/]", text)]  # fmt: skip
    assert not eaten, "rich would drop these bracketed words from --help:\n" + "\n".join(eaten)


# -- Commands shown in the README and the manual --


@dataclass(frozen=True)
class ShownCommand:
    """One `tlcbench ...` command of a shell block: where it is shown and its text, continuations joined."""

    path: Path
    line: int
    text: str

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def shown_commands(path: Path) -> list[ShownCommand]:
    """The `tlcbench` commands in the ```bash / ```sh / ```console blocks of a Markdown file."""
    found: list[ShownCommand] = []
    language: str | None = None  # of the open fence; None outside blocks
    pending: tuple[int, str] | None = None  # a command continued with a trailing backslash
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        stripped = raw.strip()
        if stripped.startswith("```"):
            language = None if language is not None else (stripped[3:].strip().split() or [""])[0]
            pending = None
            continue
        if language not in SHELL_BLOCKS:
            continue
        if pending is not None:
            start, text = pending
        else:
            start, text = number, ""
            stripped = stripped.removeprefix("$ ")
        text += stripped.removesuffix("\\") + " "
        pending = (start, text) if stripped.endswith("\\") else None
        if pending is None and re.match(r"(\S*/)?tlcbench(\s|$)", text):
            found.append(ShownCommand(path, start, text.strip()))
    return found


def _tokens(text: str) -> list[str]:
    lexer = shlex.shlex(text, posix=True, punctuation_chars="|;&")
    lexer.whitespace_split = True
    lexer.commenters = "#"
    return list(lexer)


@functools.cache
def _command_tree() -> Any:
    return typer.main.get_command(app)


def _params(command: Any, ctx: Any) -> dict[str, Any]:
    return {name: param for param in command.get_params(ctx) for name in [*param.opts, *param.secondary_opts]}


@dataclass
class _Parsed:
    """A command line resolved against the CLI: the command it names and what it gave that command."""

    command: Any
    ctx: Any
    path: list[str]
    positional: list[str]
    seen: set[str]  # the parameter names of the options given

    @property
    def name(self) -> str:
        return f"`{' '.join(self.path)}`"

    def subcommands(self) -> str:
        return ", ".join(self.command.list_commands(self.ctx))


def _parse(tokens: list[str]) -> tuple[_Parsed, list[str]]:
    """Walk the tokens (program name dropped) down the command tree; the problems met on the way."""
    root = _command_tree()
    parsed = _Parsed(root, root.make_context("tlcbench", [], resilient_parsing=True), ["tlcbench"], [], set())
    problems: list[str] = []
    index = 0
    while index < len(tokens):
        token = tokens[index]
        index += 1
        if token in SEPARATORS:
            problems.append(
                f"`{token}` after {parsed.name}: show one command per line "
                "(write `tlcbench list suites`, `tlcbench list policies` ... as separate commands)"
            )
            break
        if token in REDIRECTS:
            index += 1  # and its target
        elif token.startswith("-") and len(token) > 1:
            name, equals, _ = token.partition("=")
            param = _params(parsed.command, parsed.ctx).get(name)
            if param is None:
                problems.append(f"{parsed.name} has no option {name}")
                continue
            parsed.seen.add(param.name)
            if not (param.is_flag or param.count) and not equals:
                index += param.nargs  # its value(s): placeholders such as CKPT are fine
        elif hasattr(parsed.command, "list_commands") and not parsed.positional:
            sub = parsed.command.get_command(parsed.ctx, token)
            if sub is None:
                problems.append(f"{parsed.name} has no command {token!r} (it has: {parsed.subcommands()})")
                break
            ctx = sub.make_context(token, [], parent=parsed.ctx, resilient_parsing=True)
            parsed = _Parsed(sub, ctx, [*parsed.path, token], parsed.positional, parsed.seen)
        else:
            parsed.positional.append(token)
    return parsed, problems


def problems_of(text: str) -> list[str]:
    """What does not exist in the command line `text` names: a command, an option, an argument too many or few."""
    parsed, problems = _parse(_tokens(text)[1:])
    if problems or parsed.seen & {"help", "version"}:
        return problems
    if hasattr(parsed.command, "list_commands"):
        return [f"{parsed.name} is a command group: name one of {parsed.subcommands()}"]
    params = parsed.command.get_params(parsed.ctx)
    arguments = [param for param in params if param.param_type_name == "argument"]
    most = None if any(param.nargs < 0 for param in arguments) else sum(param.nargs for param in arguments)
    least = sum(max(param.nargs, 1) for param in arguments if param.required)
    given = parsed.positional
    if most is not None and len(given) > most:
        problems.append(f"{parsed.name} takes {most} argument(s), not {given[most:]} as well")
    if len(given) < least:
        problems.append(f"{parsed.name} needs {least} argument(s), got {len(given)}")
    missing = [p.opts[0] for p in params if p.param_type_name == "option" and p.required and p.name not in parsed.seen]
    return problems + [f"{parsed.name} needs {option}" for option in missing]


DOCUMENTED = [README, *sorted(DOCS.glob("*.md"))]


def test_every_shown_command_names_commands_and_options_that_exist() -> None:
    shown = [command for path in DOCUMENTED for command in shown_commands(path)]
    assert len(shown) > 50, "the README and the manual show their commands in ```bash blocks"
    problems = [f"{command.where()}: {problem}" for command in shown for problem in problems_of(command.text)]
    assert not problems, "commands in the docs that the CLI does not take:\n" + "\n".join(problems)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("tlcbench run --policy scripted --suite libero_goal --epsiodes 2", "`tlcbench run` has no option --epsiodes"),
        ("tlcbench runs --policy scripted", "`tlcbench` has no command 'runs'"),
        ("tlcbench policies inf tlc_dit", "`tlcbench policies` has no command 'inf'"),
        ("tlcbench list suites | policies | perturbations", "`|` after `tlcbench list`: show one command per line"),
        ("tlcbench list suites policies", "`tlcbench list` takes 1 argument(s), not ['policies'] as well"),
        ("tlcbench gallery --suite libero_goal --out g.png", "`tlcbench gallery` needs --task"),
        ("tlcbench policies", "`tlcbench policies` is a command group"),
    ],
)
def test_the_command_check_names_what_does_not_exist(text: str, problem: str) -> None:
    assert any(found.startswith(problem) for found in problems_of(text)), problems_of(text)


def test_the_command_check_takes_what_the_docs_write(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(
        "```bash\n"
        "tlcbench run --policy NAME --checkpoint CKPT --suite libero_plus_object \\\n"
        "    --category camera --out runs/x   # a comment --not-an-option\n"
        "make demo\n"
        "```\n"
        "```python\ntlcbench = 1\n```\n"
        "```console\n$ tlcbench table runs/x --by=category --ci\n```\n"
    )
    commands = shown_commands(page)
    assert [(command.line, problems_of(command.text)) for command in commands] == [(2, []), (10, [])]
    assert commands[0].text.endswith("--out runs/x   # a comment --not-an-option")


# -- The front page --


def _anchors(page: Path) -> set[str]:
    """The heading ids MkDocs gives a page (its toc extension, default slugs)."""
    converter = markdown.Markdown(extensions=["toc", "tables", "fenced_code"])
    converter.convert(page.read_text())

    def walk(tokens: list[dict[str, Any]]) -> set[str]:
        return {token["id"] for token in tokens} | {i for token in tokens for i in walk(token["children"])}

    return walk(converter.toc_tokens)  # type: ignore[attr-defined]


def test_the_readme_links_to_pages_and_sections_that_exist() -> None:
    links = re.findall(r"\]\(([^)\s]+)\)", README.read_text())
    assert links, "the README links to its manual"
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target, _, anchor = link.partition("#")
        assert (ROOT / target).is_file(), f"README.md links to {target}, which does not exist"
        if anchor:
            assert anchor in _anchors(ROOT / target), f"README.md links to {link}: {target} has no such section"


def test_the_first_screen_shows_a_checkpoint_on_the_official_camera_variants() -> None:
    first_screen = "\n".join(README.read_text().splitlines()[:40])
    commands = [c.text for c in shown_commands(README) if c.line <= 40 and c.text.startswith("tlcbench run")]
    assert any(
        "--checkpoint" in text and "--suite libero_plus" in text and "--category camera" in text for text in commands
    ), "the README's first 40 lines show no `tlcbench run --checkpoint ... --suite libero_plus* --category camera`"
    assert "](docs/liberoplus.md" in first_screen, "the README's first 40 lines do not link the LIBERO-plus page"
