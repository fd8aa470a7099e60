"""A copy of a compiled MuJoCo model's editable parameters, to undo scene edits without recompiling the scene.

A soft reset keeps the compiled model, so whatever an episode's scene perturbations wrote into it (camera poses,
lights, colours, body positions) would leak into the next episode. `ModelSnapshot` copies every numeric array of the
model and the visual, option and statistic structs right after a hard reset, and `restore` writes them back.

Left out, because copying them costs ~270 MB and ~0.5 s per LIBERO scene and no perturbation moves them: mesh, BVH,
skin, flex and height-field data, and the texels (`tex_data`, ~190 MB). Texels are undone one texture at a time
through `TextureJournal`, which keeps a texture's original texels the first time an edit asks for them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["ModelSnapshot", "TextureJournal"]

# Geometry and texels: large, and never edited by a perturbation (texels go through TextureJournal).
_UNCOPIED_PREFIXES = ("bvh_", "mesh_", "skin_", "flex_", "hfield_data", "tex_data")
_STRUCTS = ("opt", "stat", "vis.global_", "vis.quality", "vis.headlight", "vis.map", "vis.scale", "vis.rgba")


def _struct(model: Any, path: str) -> Any:
    obj = model
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _fields(obj: Any) -> list[str]:
    return [n for n in dir(obj) if not n.startswith("_") and not callable(getattr(obj, n))]


class ModelSnapshot:
    """The editable parameters of `model` as they are now; `restore(model)` writes them back in place."""

    def __init__(self, model: Any) -> None:
        self._arrays: dict[str, np.ndarray] = {}
        for name in _fields(model):
            value = getattr(model, name)
            if isinstance(value, np.ndarray) and value.flags.writeable and not name.startswith(_UNCOPIED_PREFIXES):
                self._arrays[name] = value.copy()
        self._structs: dict[str, dict[str, Any]] = {}
        for path in _STRUCTS:
            struct = _struct(model, path)
            self._structs[path] = {
                f: (v.copy() if isinstance(v, np.ndarray) else v)
                for f in _fields(struct)
                if isinstance(v := getattr(struct, f), np.ndarray | int | float)
            }

    def restore(self, model: Any) -> None:
        for name, saved in self._arrays.items():
            np.copyto(getattr(model, name), saved)
        for path, values in self._structs.items():
            struct = _struct(model, path)
            for field, saved in values.items():
                if isinstance(saved, np.ndarray):
                    np.copyto(getattr(struct, field), saved)
                else:
                    setattr(struct, field, saved)

    def differences(self, other: ModelSnapshot) -> list[str]:
        """Names of the parameters whose values differ between two snapshots (for tests and checks)."""
        changed = [n for n, saved in self._arrays.items() if not np.array_equal(other._arrays.get(n), saved)]
        for path, values in self._structs.items():
            changed += [
                f"{path}.{f}" for f, saved in values.items() if not np.array_equal(other._structs[path].get(f), saved)
            ]
        return changed


class TextureJournal:
    """Original texels of the textures edited since the last hard reset, to put back before the next episode."""

    def __init__(self) -> None:
        self._originals: dict[int, np.ndarray] = {}

    @staticmethod
    def texels(model: Any, texture_id: int) -> np.ndarray:
        """The (height, width, channels) view of texture `texture_id` inside `model.tex_data`."""
        w, h, nc = (int(a[texture_id]) for a in (model.tex_width, model.tex_height, model.tex_nchannel))
        start = int(model.tex_adr[texture_id])
        return model.tex_data[start : start + w * h * nc].reshape(h, w, nc)

    def edit(self, model: Any, texture_id: int) -> np.ndarray:
        """The writable texels of `texture_id`, their original values kept the first time."""
        view = self.texels(model, texture_id)
        self._originals.setdefault(texture_id, view.copy())
        return view

    def undo(self, model: Any, upload: Callable[[int], None]) -> None:
        """Write the original texels back and `upload` each restored texture to the renderer."""
        for texture_id, original in self._originals.items():
            self.texels(model, texture_id)[...] = original
            upload(texture_id)
        self._originals.clear()

    def forget(self) -> None:
        """A hard reset reloaded every texture from its file: nothing is left to undo."""
        self._originals.clear()
