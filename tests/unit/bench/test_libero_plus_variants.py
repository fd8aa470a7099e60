"""LIBERO-plus's official variants as tlcbench reads them, against values computed from the wheel's own code.

`tests/data/libero_plus_reference.json` was written by `scripts/libero_plus_reference.py`, which runs the wheel's
own camera functions, robot-class literals, noise tables, BDDL files and init files (nothing of ours).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from tlcbench.bench.suites.libero_plus_poses import agentview_pose, robot_init_qpos
from tlcbench.bench.suites.libero_plus_variants import (
    CATEGORIES,
    leaky_instruction,
    load_pruned_init,
    official_variants,
    variant_instruction,
)

REFERENCE = json.loads((Path(__file__).parents[2] / "data" / "libero_plus_reference.json").read_text())
PARTS = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
# LIBERO_PLUS.md, "Names": per suite, camera robot language light background noise layout.
PUBLISHED = {
    "libero_spatial": (376, 350, 390, 292, 258, 351, 385),
    "libero_object": (396, 398, 354, 297, 248, 422, 403),
    "libero_goal": (408, 409, 410, 279, 281, 379, 425),
    "libero_10": (419, 393, 383, 274, 289, 449, 312),
}


def _variant(entry: dict) -> object:
    variant = official_variants(entry["suite"])[entry["index"]]
    assert variant.name == entry["name"]
    return variant


def test_categories_from_names_reproduce_the_published_group_sizes() -> None:
    runnable = 0
    for part in PARTS:
        variants = official_variants(part)
        counts = Counter(v.category for v in variants)
        assert tuple(counts[c] for c in CATEGORIES) == PUBLISHED[part]
        assert [v.index for v in variants] == list(range(len(variants)))
        runnable += sum(not v.needs_assets for v in variants)
    # Without the assets zip: camera, robot, noise, language (6,287), the _level layouts (696) and 62 background
    # variants whose scene and textures all ship with base LIBERO (test_libero_plus_scenes.py).
    assert runnable == 6287 + 696 + 62


def test_camera_poses_equal_the_wheel_formula_for_every_reference_name() -> None:
    assert len({e["suite"] for e in REFERENCE["camera"]}) == 4
    for entry in REFERENCE["camera"]:
        variant = _variant(entry)
        assert variant.params["view"] == entry["view"]
        problem = entry["problem_class"].replace("Libero_", "LIBERO_", 1)
        pose = agentview_pose(problem, variant.params["view"])
        assert pose.pos == pytest.approx(entry["pos"], abs=1e-12), entry["name"]
        assert pose.quat == pytest.approx(entry["quat_wxyz"], abs=1e-12), entry["name"]


def test_robot_poses_equal_the_shipped_robot_classes() -> None:
    assert len(REFERENCE["robot"]) == 500
    for entry in REFERENCE["robot"]:
        assert robot_init_qpos(entry["k"]) == entry["init_qpos"]
    with pytest.raises(ValueError, match=r"1\.\.500"):
        robot_init_qpos(501)


def test_language_variants_get_their_own_bddl_instruction() -> None:
    assert len(REFERENCE["language"]) == 1537  # every language variant
    for entry in REFERENCE["language"]:
        assert variant_instruction(_variant(entry)) == entry["instruction"]


def test_leaky_instructions_are_the_file_names_as_words() -> None:
    for entry in REFERENCE["leaky_instruction"]:
        assert leaky_instruction(_variant(entry)) == entry["instruction"]


def test_init_states_are_the_wheel_files_rows() -> None:
    for entry in REFERENCE["init_states"]:
        variant = _variant(entry)
        if entry["file"].startswith("init_files/libero_newobj/"):
            assert variant.category == "layout"
        assert variant.init_file == entry["file"]
        row = load_pruned_init(variant.init_file)[entry["row"]]
        assert hashlib.sha256(np.ascontiguousarray(row).tobytes()).hexdigest() == entry["sha256"]


def test_base_init_states_equal_libero_pro_benchmarks() -> None:
    from tlcbench.bench.suites.libero_tasks import init_states

    variant = official_variants("libero_goal")[0]
    base_id = next(i for i, t in enumerate(_base_tasks("libero_goal")) if t.name == variant.base_task)
    assert np.array_equal(load_pruned_init(variant.init_file), init_states("libero_goal", base_id))


def _base_tasks(part: str) -> tuple:
    from tlcbench.bench.suites.libero_tasks import suite_tasks

    return suite_tasks(part)


def test_a_missing_or_other_version_wheel_is_one_clear_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from importlib import metadata

    from tlcbench.bench.suites import libero_plus_variants as variants

    class Other:
        version = "0.1.4"

    def missing(name: str) -> object:
        raise metadata.PackageNotFoundError(name)

    for fake, expected in (
        (missing, "is not installed: run `make setup`"),
        (lambda name: Other(), "0.1.4 is installed"),
    ):
        variants.package_root.cache_clear()
        monkeypatch.setattr(variants.metadata, "distribution", fake)
        with pytest.raises(variants.LiberoPlusDataError, match=re.escape(expected)) as caught:
            variants.package_root()
        assert "\n" not in str(caught.value) and isinstance(caught.value, ValueError)
    monkeypatch.undo()
    variants.package_root.cache_clear()
    assert (variants.package_root() / "benchmark").is_dir()
