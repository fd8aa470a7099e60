"""The paper's layouts on hand-made records whose numbers are worked out by hand in the comments."""

from __future__ import annotations

import pytest

from tests.support.records import BASELINE, OURS, SUITE_RECORDS, episode, group_records
from tlcbench.reports.layouts import POOLED, LayoutError, policy_labels, success_layout

# -- By suite: the pooled total is not the mean of the columns --


def test_by_suite_pools_episodes_and_keeps_the_mean_of_columns_apart() -> None:
    layout = success_layout(SUITE_RECORDS, by="suite", with_mean=True)
    assert layout.columns == ("Object", "Spatial", "Goal", "Long-10", POOLED)
    (row,) = layout.rows
    object_, spatial, goal, long10, pooled = row.cells
    assert (object_.n, object_.successes, object_.errors) == (4, 3, 1)
    assert (goal.n, goal.successes) == (1, 0)
    assert spatial.n == long10.n == 0 and spatial.rate is None
    assert (pooled.n, pooled.successes, pooled.errors) == (5, 3, 1)
    assert pooled.rate == pytest.approx(0.60)
    assert row.mean == pytest.approx(0.375)  # the number the pooled column must not show
    assert row.errors == 1


def test_errors_are_never_failures() -> None:
    only_errors = [episode(OURS, "x", False, status="error"), episode(OURS, "y", False, status="error")]
    (row,) = success_layout(only_errors, by="suite").rows
    assert (row.cells[0].n, row.cells[0].errors, row.cells[0].rate) == (0, 2, None)


def test_mean_is_only_added_when_asked() -> None:
    (row,) = success_layout(SUITE_RECORDS, by="suite").rows
    assert row.mean is None


# -- By group, with a paired comparison --


def test_by_group_has_the_paper_columns_and_a_composed_one_only_when_present() -> None:
    layout = success_layout(group_records(), by="group")
    assert layout.columns == (
        "Camera",
        "Robot",
        "Language",
        "Light",
        "Background",
        "Noise",
        "Layout",
        "Camera+Light",
        POOLED,
    )
    base, ours = layout.rows
    assert (base.policy, ours.policy) == (BASELINE, OURS)
    assert (base.cells[0].n, base.cells[0].successes, base.cells[0].errors) == (8, 3, 1)
    assert (ours.cells[0].n, ours.cells[0].successes) == (10, 8)
    assert all(cell.n == 0 for cell in ours.cells[1:7])
    assert (base.cells[-1].n, base.cells[-1].successes) == (10, 4)  # u1 is not in the total
    assert ours.cells[-1].rate == pytest.approx(10 / 12)
    assert (
        "Camera+Light"
        not in success_layout([r for r in group_records() if "+" not in r["perturbation"]["group"]], by="group").columns
    )


def test_vs_pairs_the_same_variants_and_tests_them_with_mcnemar() -> None:
    layout = success_layout(group_records(), by="group", reference=BASELINE)
    base, ours = layout.rows
    assert base.changes is None  # the reference has no change against itself
    camera, composed, pooled = ours.changes[0], ours.changes[7], ours.changes[-1]
    assert (camera.pairs, camera.only_compared, camera.only_reference) == (8, 4, 1)  # v11, v12 are unpaired
    assert camera.change_pp == pytest.approx(37.5)
    assert camera.p_value == pytest.approx(0.375)
    assert (composed.pairs, composed.change_pp, composed.p_value) == (2, pytest.approx(50.0), 1.0)
    assert (pooled.pairs, pooled.only_compared, pooled.only_reference) == (10, 5, 1)
    assert pooled.change_pp == pytest.approx(40.0)
    assert pooled.p_value == pytest.approx(0.21875)
    assert ours.changes[1].pairs == 0 and ours.changes[1].p_value is None  # no robot episodes


def test_by_level_puts_the_policies_of_a_group_side_by_side() -> None:
    layout = success_layout(group_records(), by="level")
    assert layout.key_names == ("Group",)
    assert layout.columns == ("Level 1", "Level 2", "Level 3", "Level 4", "Level 5", POOLED)
    assert [(row.keys[0], row.policy) for row in layout.rows] == [
        ("Camera", BASELINE),
        ("Camera", OURS),
        ("Camera+Light", BASELINE),
        ("Camera+Light", OURS),
    ]
    base_camera, ours_camera = layout.rows[:2]
    assert [c.rate for c in base_camera.cells[:5]] == [1.0, 0.0, 0.0, 0.5, None]  # level 5: only an error
    assert base_camera.cells[4].errors == 1
    assert [c.rate for c in ours_camera.cells[:5]] == [1.0, 1.0, 1.0, 0.0, 1.0]


def test_best_value_per_column_is_marked_within_a_block_ties_included() -> None:
    layout = success_layout(group_records(), by="level", with_mean=True)
    best = layout.best()
    assert (0, 0) in best and (1, 0) in best  # level 1: both 100 %, a tie
    assert (1, 1) in best and (0, 1) not in best
    assert (0, 3) in best  # level 4: base 50 % beats ours 0 %
    assert (1, 4) not in best  # level 5: base has no rate, so ours is compared with nothing
    # Camera+Light: a block of its own, compared only with itself.
    assert (3, 0) not in best and (3, 1) in best
    assert (1, 6) in best  # the mean column: ours (1 + 1 + 1 + 0 + 1) / 5 = 80 % against base 37.5 %
    single = success_layout(SUITE_RECORDS, by="suite")
    assert single.best() == set()  # one row: nothing to compare


def test_by_task_is_one_row_per_policy_and_task() -> None:
    records = [episode(OURS, "a", True, task_id=2), episode(OURS, "b", False, task_id=10), episode(OURS, "c", True)]
    layout = success_layout(records, by="task")
    assert layout.columns == ("Success",) and not layout.pooled
    assert [row.keys for row in layout.rows] == [
        ("libero_object", "0", "task_0"),
        ("libero_object", "2", "task_2"),
        ("libero_object", "10", "task_10"),  # numeric order, not "10" < "2"
    ]


def test_labels_tell_apart_checkpoints_of_one_policy() -> None:
    records = [
        episode(OURS, "a", True, checkpoint="/ckpt/full"),
        episode(OURS, "a", False, checkpoint="/ckpt/no_film"),
        episode(BASELINE, "a", False),
    ]
    assert list(policy_labels(records).values()) == ["tlc_dit [full]", "tlc_dit [no_film]", BASELINE]
    layout = success_layout(records, by="suite", reference="tlc_dit [full]")
    assert [row.policy for row in layout.rows] == ["tlc_dit [full]", "tlc_dit [no_film]", BASELINE]


# -- Bad input --


def test_group_layout_of_unperturbed_records_says_what_would_work() -> None:
    with pytest.raises(LayoutError, match=r"no perturbed episode.*by suite or by task"):
        success_layout(SUITE_RECORDS, by="level")


def test_pooling_over_different_suites_per_policy_is_refused_with_the_choices() -> None:
    records = [
        episode(BASELINE, "a", True, group="camera", level=1),
        episode(OURS, "b", True, group="camera", level=1, suite="libero_goal"),
    ]
    with pytest.raises(LayoutError) as error:
        success_layout(records, by="group")
    message = str(error.value)
    assert "multitask_dit: libero_object; tlc_dit: libero_goal" in message
    assert "choices: libero_goal, libero_object" in message
    success_layout(records, by="suite")  # columns per suite: nothing is pooled across them


def test_unknown_reference_lists_the_policies() -> None:
    with pytest.raises(LayoutError, match="unknown --vs policy 'smolvla'; valid: multitask_dit, tlc_dit"):
        success_layout(group_records(), by="group", reference="smolvla")


def test_records_without_the_documented_fields_are_named() -> None:
    with pytest.raises(LayoutError, match=r"record k1 has no field 'perturbation\.group'"):
        success_layout([{"key": "k1", "suite": "libero_object", "policy": {"name": "x"}, "perturbation": {}}], "group")
