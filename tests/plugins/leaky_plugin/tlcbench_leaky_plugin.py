"""Two faults `tlcbench check` must name: a draw from global random state, and an edit that outlives its episode."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from tlcbench.perturbations.base import SceneEdit, check_level


class LeakyTint(SceneEdit):
    """Darkens every texture, written straight into `tex_data` (not through `scene.texture_texels`): it leaks."""

    group: ClassVar[str] = "leaky"
    name: ClassVar[str] = "leaky_tint"
    description: ClassVar[str] = "a broken plugin: global-random draw, texels that stay dark after the episode"

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        return {"factor": float(1 - 0.15 * level * np.random.random())}  # wrong: global random state

    def apply(self, scene: Any) -> dict[str, Any]:
        m = scene.model
        m.tex_data[:] = (m.tex_data * self.params["factor"]).astype(m.tex_data.dtype)  # wrong: no undo journal
        for texture in range(m.ntex):
            scene.upload_texture(texture)
        return {}
