"""The benchmark's words and defaults, declared once: every room takes them from here.

>>> GROUPS[0], LEVELS[-1], N_INIT_STATES
('camera', 5, 50)
"""

from __future__ import annotations

__all__ = ["DEFAULT_EPISODES", "DEFAULT_LEVELS", "GROUPS", "LEVELS", "NOOP_ACTION", "N_INIT_STATES",
           "TRAINED_IMAGE_SIZE"]  # fmt: skip

# The seven perturbation groups, in the order of the paper's tables (and of LIBERO-plus's categories).
GROUPS = ("camera", "robot", "language", "light", "background", "noise", "layout")
# Severity levels of a graded perturbation; 0 is the unperturbed episode.
LEVELS = (1, 2, 3, 4, 5)
DEFAULT_LEVELS = "1-5"
# LIBERO ships 50 init states per task; an episode index is an init state index.
N_INIT_STATES = 50
DEFAULT_EPISODES = 5  # per task (a benchmark suite may say otherwise: LIBERO-plus's variants run one each)
# LIBERO's no-op: no motion, gripper open (-1).
NOOP_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
# The camera side the paper's policies were trained on (LeRobot's LIBERO datasets): untrained configs take it.
TRAINED_IMAGE_SIZE = 224
