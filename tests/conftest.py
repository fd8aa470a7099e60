"""Shared fixtures: the tiny offline encoders (built once per session; real LIBERO envs are shared per module)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is first imported

import pytest

from tlcbench.policies.tiny import TinyEncoders, build_tiny_encoders


@pytest.fixture(scope="session")
def tiny_encoders(tmp_path_factory: pytest.TempPathFactory) -> TinyEncoders:
    """Tiny random CLIP, DINOv2 and SmolVLM folders standing in for the hub encoders."""
    return build_tiny_encoders(tmp_path_factory.mktemp("encoders"))
