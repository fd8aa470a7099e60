"""Probes: what a policy does when one camera shows nothing. Not a robustness group with severities but a question
to the policy: does it use this camera at all, and how much? (A policy that keeps its success with the agentview
blanked does not look at it, and a camera perturbation cannot harm it.)

Each probe replaces every frame of one camera by black, from the first frame on; its only level is 5 (nothing of
the picture is left), `--levels` other than 5 is refused, and `--perturb all` leaves probes out::

    tlcbench run --policy act --checkpoint CKPT --suite libero_object --tasks 0 --episodes 10 \\
        --perturb blank_agentview,blank_wrist --levels 5 --out runs/probe
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from tlcbench.perturbations.base import ObservationEdit, check_level

__all__ = ["BlankAgentview", "BlankCamera", "BlankWrist"]


class BlankCamera(ObservationEdit):
    """Every frame of the cameras in `params["cameras"]` (observation keys) is black."""

    group: ClassVar[str] = "probe"
    levels: ClassVar[tuple[int, ...]] = (5,)
    graded: ClassVar[bool] = False
    blanked: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        if level not in cls.levels:
            raise ValueError(f"{cls.name} has level 5 only (nothing of the picture is left), got {level}")
        return {"cameras": list(cls.blanked)}

    def transform(self, image: npt.NDArray[np.uint8], camera: str) -> npt.NDArray[np.uint8]:
        return np.zeros_like(image)


class BlankAgentview(BlankCamera):
    """The agentview (observation key `image`) is black; the wrist camera is untouched."""

    name: ClassVar[str] = "blank_agentview"
    description: ClassVar[str] = "probe: every agentview frame black (does the policy use the agentview?)"
    blanked: ClassVar[tuple[str, ...]] = ("image",)


class BlankWrist(BlankCamera):
    """The wrist camera (observation key `image2`) is black; the agentview is untouched."""

    name: ClassVar[str] = "blank_wrist"
    description: ClassVar[str] = "probe: every wrist-camera frame black (does the policy use the wrist camera?)"
    blanked: ClassVar[tuple[str, ...]] = ("image2",)
