"""Session fixtures of the policy tests: LIBERO-shaped normalisation statistics."""

from __future__ import annotations

from typing import Any

import pytest


@pytest.fixture(scope="session")
def libero_stats() -> dict[str, dict[str, Any]]:
    """Normalisation statistics shaped like a LIBERO dataset's (state 8, action 7, RGB images)."""
    import torch

    def stats(dim: int | tuple[int, ...]) -> dict[str, Any]:
        shape = (dim,) if isinstance(dim, int) else dim
        return {
            "mean": torch.full(shape, 0.1),
            "std": torch.full(shape, 0.5),
            "min": torch.full(shape, -1.0),
            "max": torch.full(shape, 1.0),
        }

    image = stats((3, 1, 1)) | {"mean": torch.full((3, 1, 1), 0.45), "std": torch.full((3, 1, 1), 0.25)}
    return {
        "observation.state": stats(8),
        "action": stats(7),
        "observation.images.image": image,
        "observation.images.image2": image,
    }
