"""Robot models, one module per kind (:mod:`workbench.robots.base` for the interface).

To add a kind: write ``workbench/robots/NAME.py`` with a :class:`~workbench.robots.base.RobotModel`
subclass (pose, error-state and input names; CasADi plant, error rows, canonical pose, the
reference's nominal inputs) and add it to :data:`KINDS` below.
"""

from __future__ import annotations

from .base import CONVENTIONS, RobotModel, wrap_angle
from .kinematic_unicycle import KinematicUnicycle
from .unicycle import Unicycle

#: Registered kinds (the first is the default).
KINDS: dict[str, RobotModel] = {m.kind: m for m in (Unicycle(), KinematicUnicycle())}
DEFAULT = "unicycle"


def get(kind: str = DEFAULT) -> RobotModel:
    """The model of robot ``kind`` (one line error naming ``robot.kind`` for an unknown kind)."""
    from .. import validation as V

    V.choice("robot.kind", kind, tuple(KINDS))
    return KINDS[kind]


__all__ = ["CONVENTIONS", "DEFAULT", "KINDS", "KinematicUnicycle", "RobotModel", "Unicycle", "get", "wrap_angle"]
