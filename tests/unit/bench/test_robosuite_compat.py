"""robosuite 1.4.1's link 7 collision geom on tlcbench's robosuite 1.4.0 Panda (no simulator built: XML only).

The compiled models and episodes are compared with robosuite 1.4.1's in tests/integration/bench/test_reference_stack.py.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import pytest

from tlcbench.bench.suites import robosuite_compat


def _panda() -> Any:
    from robosuite.models.robots import Panda

    return Panda(idn=0)


def test_the_panda_gets_the_geom_as_a_contact_geom_before_the_hand() -> None:
    import robosuite

    if robosuite.__version__ != robosuite_compat.ROBOSUITE_WITHOUT_LINK7_COLLISION:
        pytest.skip(f"robosuite {robosuite.__version__} ships the geom itself")
    assert robosuite_compat.apply()
    assert robosuite_compat.apply()  # idempotent: one geom, however often it is applied
    panda = _panda()
    assert "robot0_link7_collision" in panda.contact_geoms
    link7 = panda.worldbody.find(".//body[@name='robot0_link7']")
    assert link7 is not None
    children = [(c.tag, c.get("name")) for c in link7]
    assert children.count(("geom", "robot0_link7_collision")) == 1
    # Where 1.4.1's file has it: after the visual geoms, right before the hand body.
    assert children.index(("geom", "robot0_link7_collision")) + 1 == children.index(("body", "robot0_right_hand"))
    geom = link7.find("./geom[@name='robot0_link7_collision']")
    assert geom is not None
    assert {k: geom.get(k) for k in ("type", "group", "mesh")} == {"type": "mesh", "group": "0", "mesh": "robot0_link7"}


def test_a_panda_that_has_the_geom_is_left_alone() -> None:
    worldbody = ET.fromstring(
        "<worldbody><body name='link7'><geom name='v'/><body name='right_hand'/></body></worldbody>"
    )
    assert robosuite_compat.add_link7_collision(worldbody)
    before = ET.tostring(worldbody)
    assert not robosuite_compat.add_link7_collision(worldbody)
    assert ET.tostring(worldbody) == before
    assert [c.get("name") for c in worldbody.find("body")] == ["v", "link7_collision", "right_hand"]


def test_other_robosuite_releases_are_not_patched(monkeypatch: pytest.MonkeyPatch) -> None:
    import robosuite

    monkeypatch.setattr(robosuite, "__version__", "1.4.1")
    assert not robosuite_compat.apply()
