"""From --perturb/--levels/--variants and named grids to episode perturbations."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.perturbing import (
    GROUP_ORDER,
    draw_params,
    group_members,
    parse_levels,
    plus_grid,
    resolve_selection,
)
from tlcbench.bench.engine.registry import SUITES, UnknownNameError
from tlcbench.policies.base import PolicyIdentity


def test_every_paper_group_is_registered() -> None:
    members = group_members()
    assert set(GROUP_ORDER) <= set(members)
    assert len(members["noise"]) >= 7


def test_selection_expands_groups_and_composes_with_plus() -> None:
    noise = group_members()["noise"]
    assert resolve_selection("none") == ()
    assert resolve_selection("noise") == tuple((n,) for n in noise)
    assert resolve_selection("camera+robot") == (("camera_pose", "robot_init"),)
    assert resolve_selection("camera_pose,camera") == (("camera_pose",),)  # no duplicates
    graded = [n for group, names in group_members().items() if group != "probe" for n in names]
    assert resolve_selection("all") == tuple((n,) for n in graded)  # probes are asked for by name
    assert resolve_selection("probe") == (("blank_agentview",), ("blank_wrist",))
    with pytest.raises(UnknownNameError, match="did you mean 'camera'"):
        resolve_selection("camra")
    with pytest.raises(ValueError, match="two perturbations of one group"):
        resolve_selection("camera_pose+camera")


@pytest.mark.parametrize(("text", "levels"), [("1-5", (1, 2, 3, 4, 5)), ("3", (3,)), ("1,3-4", (1, 3, 4))])
def test_levels(text: str, levels: tuple[int, ...]) -> None:
    assert parse_levels(text) == levels


@pytest.mark.parametrize("text", ["0", "6", "2-7", "x", ""])
def test_bad_levels(text: str) -> None:
    with pytest.raises(ValueError, match=r"1\.\.5|1-5"):
        parse_levels(text)


def test_every_choice_meets_every_level_with_distinct_variants() -> None:
    spec = RunSpec(
        policy="zero",
        checkpoint=None,
        suite="libero_object",
        tasks={"libero_object": (0,)},
        episodes=2,
        perturbations=(("camera_pose",), ("paraphrase", "robot_init")),
        levels=(1, 4),
        variants=3,
    )
    episodes = spec.expand(SUITES.get("libero_object"), PolicyIdentity("zero"))
    assert len(episodes) == 2 * 2 * 2 * 3
    assert len({e.key for e in episodes}) == len(episodes)
    cells = Counter((e.perturbation.group, e.perturbation.level) for e in episodes)
    assert cells[("camera", 4)] == 6 and cells[("language+robot", 1)] == 6
    # every policy meets the same variants: the variant ignores the policy
    other = spec.expand(SUITES.get("libero_object"), PolicyIdentity("random"))
    assert [e.variant for e in episodes] == [e.variant for e in other]


def test_same_episode_seed_same_parameters() -> None:
    spec = RunSpec(
        policy="zero", checkpoint=None, suite="libero_spatial", perturbations=(("camera_pose",),), levels=(2,)
    )
    first, second = spec.expand(SUITES.get("libero_spatial"), PolicyIdentity("zero"))[:2]
    again = draw_params(first.perturbation.parts, 2, first.seeds()[1])
    assert draw_params(first.perturbation.parts, 2, first.seeds()[1]) == again
    assert draw_params(second.perturbation.parts, 2, second.seeds()[1]) != again
    assert isinstance(again[0]["azimuth_deg"], float) and not isinstance(again[0]["azimuth_deg"], np.floating)


def test_plus_grid_is_libero_plus_sized_with_equal_groups() -> None:
    grid = plus_grid()
    spec = RunSpec(policy="zero", checkpoint=None, suite="libero", episodes=1, grid="plus")
    episodes = spec.expand(SUITES.get(grid["suite"]), PolicyIdentity("zero"))
    assert 9_000 <= len(episodes) <= 11_000
    per_group = Counter(e.perturbation.group for e in episodes)
    assert set(per_group) == set(GROUP_ORDER) and len(set(per_group.values())) == 1
    noise = Counter(e.perturbation.name for e in episodes if e.perturbation.group == "noise")
    assert len(noise) == len(group_members()["noise"]) and max(noise.values()) - min(noise.values()) <= 40
    assert {e.suite for e in episodes} == {"libero_object", "libero_spatial", "libero_goal", "libero_10"}
