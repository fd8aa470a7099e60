"""What the `tlcbench reproduce` tests share: the smoke recipe as text, variants of it as files, the tables."""

from __future__ import annotations

import sys
from pathlib import Path

from tlcbench.bench.tools.recipes import RECIPE_DIR

TLCBENCH = str(Path(sys.executable).parent / "tlcbench")
SMOKE = (RECIPE_DIR / "smoke.toml").read_text()


def variant(tmp_path: Path, replace: dict[str, str]) -> Path:
    """The smoke recipe with some lines replaced, as a file."""
    text = SMOKE
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "recipe.toml"
    path.write_text(text)
    return path


def tables_of(out: Path) -> dict[str, bytes]:
    """Every file the reproduction wrote under tables/, by name."""
    return {path.name: path.read_bytes() for path in sorted((out / "tables").iterdir())}
