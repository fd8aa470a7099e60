"""The manual's Python examples, executed as written: what a plugin author or a Gymnasium user copies must work.

They live on their manual pages (docs/perturbations.md, docs/gymnasium.md); the README points there.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tlcbench.bench.suites.libero import LiberoTaskEnv

DOCS = Path(__file__).parents[2] / "docs"


def _python_block_after(page: str, heading: str) -> str:
    text = (DOCS / page).read_text()
    section = text[text.index(heading) :]
    found = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert found is not None, f"no python block after {heading!r} in docs/{page}"
    return found.group(1)


def test_the_plugin_example_runs_as_written() -> None:
    namespace: dict = {}
    source = _python_block_after("perturbations.md", "## Write your own perturbation")
    exec(compile(source, "docs/perturbations.md", "exec"), namespace)
    cls = namespace["ColorInvert"]
    params = cls.draw(np.random.default_rng(0), level=3)
    assert params == cls.draw(np.random.default_rng(0), level=3)  # a function of the generator alone
    edit = cls(LiberoTaskEnv("libero_spatial", 0), params)  # the env is built lazily: nothing is compiled here
    frame = np.full((8, 8, 3), 200, np.uint8)
    inverted = edit.transform(frame, "image")
    assert inverted.shape == frame.shape and inverted.dtype == np.uint8 and (inverted < frame).all()
    obs = edit._edit({"pixels": {"image": frame, "image2": frame}})  # only the cameras it names
    assert np.array_equal(obs["pixels"]["image2"], frame) and not np.array_equal(obs["pixels"]["image"], frame)


def test_the_gymnasium_example_runs_as_written() -> None:
    namespace: dict = {}
    exec(compile(_python_block_after("gymnasium.md", "# Plain Gymnasium use"), "docs/gymnasium.md", "exec"), namespace)
    obs, env = namespace["obs"], namespace["env"]
    try:
        assert obs["pixels"]["image"].shape == (128, 128, 3) and not namespace["terminated"]
    finally:
        env.close()
