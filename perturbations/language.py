"""Language: the instruction rewritten by code from LIBERO's own vocabulary, in five levels of severity.

1. synonyms for verbs and nouns ("pick up" -> "grab", "bowl" -> "dish");
2. synonyms plus a polite or imperative frame ("Could you ...?");
3. a verbose frame around the task ("Your job in this scene is simple: ...");
4. plus distractor clauses naming other LIBERO objects ("Don't touch the ketchup.");
5. indirect phrasing stating the goal rather than the action, plus distractors.

Rewrites are deterministic given the parameters (level, seed) and never mention the perturbation itself (LIBERO-plus
built instructions from file names, leaking "view 0 0 100 ..." into ~7,000 prompts).

>>> Paraphrase.rewrite_text("put the bowl on the plate", level=1, seed=3)
'drop the basin on the plate'
"""

from __future__ import annotations

import re
from typing import Any, ClassVar

import numpy as np

from tlcbench.perturbations.base import InstructionEdit, check_level

__all__ = ["Paraphrase"]

# Phrase -> alternatives, longest phrases first so "pick up" wins over "up". An alternative replaces the phrase, so it
# never contains it ("plate" -> "platter plate" would read as a word added beside it); verbs may keep it ("pull open").
SYNONYMS: dict[str, tuple[str, ...]] = {
    "pick up": ("grab", "lift", "take", "pick"),
    "put": ("place", "set", "move", "drop"),
    "place": ("put", "set", "position", "leave"),
    "turn on": ("switch on", "activate", "power on"),
    "turn off": ("switch off", "deactivate", "power off"),
    "open": ("pull open", "slide open"),
    "close": ("shut",),
    "push": ("slide", "shove"),
    "stack": ("pile", "put"),
    "bowl": ("dish", "basin"),
    "plate": ("platter", "saucer"),
    "mug": ("cup", "tumbler"),
    "basket": ("bin", "hamper"),
    "drawer": ("compartment", "cubby"),
    "cabinet": ("cupboard", "dresser"),
    "stove": ("cooktop", "burner", "hob"),
    "book": ("volume", "hardcover"),
    "caddy": ("desk organizer", "holder"),
    "tray": ("salver",),
    "shelf": ("ledge", "rack"),
    "frying pan": ("skillet", "pan"),
    "microwave": ("countertop oven",),
    "bottle": ("flask",),
    "box": ("carton", "package"),
    "on top of": ("onto", "upon"),
    "next to": ("beside", "by"),
    "black": ("dark",),
    "white": ("pale",),
    "wooden": ("timber", "wood"),
}
# Other LIBERO objects, for distractor clauses.
DISTRACTORS = (
    "ketchup bottle",
    "milk carton",
    "orange juice",
    "alphabet soup can",
    "tomato sauce",
    "butter",
    "cream cheese",
    "chocolate pudding",
    "salad dressing",
    "bbq sauce",
    "wine bottle",
    "moka pot",
    "red coffee mug",
    "yellow book",
    "ramekin",
    "cookie box",
)
POLITE = ("please {}.", "could you {}?", "{}, please.", "I need you to {}.", "would you {}?")
VERBOSE = (
    "Your job in this scene is simple: {}. Take your time and be careful.",
    "Here is what should happen next: {}. Nothing else needs to change.",
    "Look at the table in front of you. The task is to {}, and then stop.",
    "For this episode the goal is the following: {}. Move carefully.",
)
DISTRACTOR_CLAUSES = (
    "Don't touch the {}.",
    "Leave the {} where it is.",
    "The {} is not part of this task.",
    "Ignore the {} completely.",
)
# Goal statements for level 5, from the task's own instruction; the first pattern that matches wins.
_PLACE = r"(on top of|on|into|inside|in)"
_THING = r"(the (?:(?! and ).)+)"  # a noun phrase without " and ": compound tasks are split into clauses first
INDIRECT = (
    (re.compile(rf"^pick up (the .+) and (?:place|put) it {_PLACE} (the .+)$"), "{2} should end up with {0} {1} it"),
    (re.compile(rf"^(?:put|place) {_THING} {_PLACE} {_THING}$"), "{2} should end up with {0} {1} it"),
    (re.compile(rf"^turn on {_THING}$"), "{0} ought to be switched on"),
    (re.compile(rf"^turn off {_THING}$"), "{0} ought to be switched off"),
    (re.compile(rf"^open {_THING}$"), "{0} should stand open"),
    (re.compile(rf"^close {_THING}$"), "{0} should end up shut"),
)


_VOCABULARY = re.compile(r"\b(" + "|".join(re.escape(k) for k in sorted(SYNONYMS, key=len, reverse=True)) + r")\b")


def _substitute(text: str, rng: np.random.Generator, rate: float) -> str:
    """Replace vocabulary phrases by synonyms, each with probability `rate`, and at least one."""
    found = list(_VOCABULARY.finditer(text))
    if not found:
        return text
    chosen = {i for i in range(len(found)) if rng.random() < rate} or {int(rng.integers(len(found)))}
    pieces, last = [], 0
    for i, match in enumerate(found):
        options = SYNONYMS[match.group(1)]
        pieces += [
            text[last : match.start()],
            str(options[rng.integers(len(options))]) if i in chosen else match.group(1),
        ]
        last = match.end()
    return "".join([*pieces, text[last:]])


def _indirect(text: str) -> str | None:
    """The goal stated instead of the action, clause by clause; None if a clause has no goal form."""
    whole = _indirect_clause(text)
    if whole is not None:
        return whole + "."
    clauses = [_indirect_clause(c) for c in text.split(" and ")]
    if len(clauses) < 2 or any(c is None for c in clauses):
        return None
    return "; ".join(clauses) + "."  # type: ignore[arg-type]


def _indirect_clause(text: str) -> str | None:
    for pattern, template in INDIRECT:
        found = pattern.match(text)
        if found:
            goal = template.format(*found.groups())
            return goal[0].upper() + goal[1:]
    return None


def _distractors(text: str, rng: np.random.Generator, count: int) -> list[str]:
    absent = [name for name in DISTRACTORS if name.split()[0] not in text]
    picks = rng.choice(len(absent), size=min(count, len(absent)), replace=False)
    return [DISTRACTOR_CLAUSES[rng.integers(len(DISTRACTOR_CLAUSES))].format(absent[i]) for i in picks]


class Paraphrase(InstructionEdit):
    """The instruction rewritten: synonyms, polite and verbose frames, distractor clauses, indirect goals."""

    group: ClassVar[str] = "language"
    name: ClassVar[str] = "paraphrase"
    description: ClassVar[str] = "instruction rewrites: synonyms, frames, distractor clauses, indirect phrasing"
    version: ClassVar[int] = 2  # 2: a synonym never keeps the word it replaces ("platter plate")

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        return {"level": level, "seed": int(rng.integers(2**31))}

    def rewrite(self, instruction: str) -> str:
        rewritten = self.rewrite_text(instruction, self.params["level"], self.params["seed"])
        self.params["instruction"] = rewritten  # recorded with the parameters, for reading the results
        return rewritten

    @staticmethod
    def rewrite_text(instruction: str, level: int, seed: int) -> str:
        check_level(level)
        rng = np.random.default_rng(seed)
        text = " ".join(instruction.lower().split())
        if level == 5:
            goal = _indirect(text)
            if goal is not None:
                return " ".join([goal, *_distractors(text, rng, 2)])
        core = _substitute(text, rng, rate={1: 0.6, 2: 0.8}.get(level, 1.0))
        if level == 1:
            return core
        if level == 2:
            return POLITE[rng.integers(len(POLITE))].format(core).capitalize()
        framed = VERBOSE[rng.integers(len(VERBOSE))].format(core)
        if level == 3:
            return framed
        return " ".join([framed, *_distractors(text, rng, 1 if level == 4 else 2)])
