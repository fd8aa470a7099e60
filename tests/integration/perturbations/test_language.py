"""paraphrase: only the instruction given to the policy changes; rewrites are deterministic and leak no ids."""

from __future__ import annotations

import re

import numpy as np
import pytest

from tlcbench.bench.suites.libero import suite_tasks
from tlcbench.perturbations.language import Paraphrase


def test_changes_the_instruction_only(spatial_env, rollout) -> None:
    plain, plain_info, plain_states = rollout(spatial_env, steps=2)
    params = Paraphrase.draw(np.random.default_rng(0), level=4)
    env = Paraphrase(spatial_env, params)
    obs, info, states = rollout(env, steps=2)
    assert info["instruction"] != plain_info["instruction"] == spatial_env.task.instruction
    for a, b in zip(plain, obs, strict=True):
        np.testing.assert_array_equal(a["pixels"]["image"], b["pixels"]["image"])
    for a, b in zip(plain_states, states, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("suite", ["libero_spatial", "libero_object", "libero_goal", "libero_10"])
def test_every_level_rewrites_deterministically_without_leaking_ids(suite: str) -> None:
    for task in suite_tasks(suite):
        seen = set()
        for level in range(1, 6):
            text = Paraphrase.rewrite_text(task.instruction, level, seed=11)
            assert text == Paraphrase.rewrite_text(task.instruction, level, seed=11)
            assert text.lower().rstrip(".?") != task.instruction.lower()
            assert not re.search(r"\d|level|seed|perturb|variant|init", text.lower()), text
            seen.add(text)
        assert len(seen) == 5  # five levels, five different rewrites


def test_draws_differ_by_seed() -> None:
    a = Paraphrase.draw(np.random.default_rng(1), 3)
    assert a == Paraphrase.draw(np.random.default_rng(1), 3) != Paraphrase.draw(np.random.default_rng(2), 3)


VERBS_WITH_PARTICLES = {"open"}  # "pull open" replaces "open": a verb, not a word added beside a noun


def test_a_synonym_replaces_its_phrase_never_keeps_it_beside() -> None:
    from tlcbench.perturbations.language import SYNONYMS

    for phrase, alternatives in SYNONYMS.items():
        for alternative in alternatives:
            if phrase not in VERBS_WITH_PARTICLES:
                assert not re.search(rf"\b{re.escape(phrase)}\b", alternative), (phrase, alternative)
    # Over every LIBERO instruction, level and many seeds: no phrase next to one of its own synonyms.
    pairs = {(a, p) for p, alts in SYNONYMS.items() for a in alts} | {
        (p, a) for p, alts in SYNONYMS.items() for a in alts
    }
    for suite in ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90"):
        for task in suite_tasks(suite):
            for level in range(1, 5):
                for seed in range(10):
                    words = re.sub(r"[^a-z ]", " ", Paraphrase.rewrite_text(task.instruction, level, seed).lower())
                    text = " ".join(words.split())
                    for a, b in pairs:
                        assert f" {a} {b} " not in f" {text} ", (task.instruction, level, seed, text)
    fixed = Paraphrase.rewrite_text(
        "pick up the black bowl between the plate and the ramekin and place it on the plate", 1, 7
    )
    assert "platter plate" not in fixed and "serving plate" not in fixed
