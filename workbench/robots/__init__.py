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


def check_policy_robot(data, problem, what: str = "policy") -> None:
    """Raise unless the policy ``data`` was trained for ``problem``'s robot kind (its meta's
    ``robot``; files written before robot kinds existed are the unicycle's).  The neighbourhood
    dimension alone cannot tell: 4 (K + 1) for the unicycle equals 3 (K' + 1) for other K'."""
    from ..errors import ConfigError

    kind = (data.meta or {}).get("robot", DEFAULT)
    if kind != problem.robot_kind:
        raise ConfigError(what, f"was trained for the robot kind {kind!r}, this problem's robot is "
                                f"{problem.robot_kind!r} ([robot] kind)")


def get(kind: str = DEFAULT) -> RobotModel:
    """The model of robot ``kind`` (one line error naming ``robot.kind`` for an unknown kind)."""
    from .. import validation as V

    V.choice("robot.kind", kind, tuple(KINDS))
    return KINDS[kind]


__all__ = ["CONVENTIONS", "DEFAULT", "KINDS", "KinematicUnicycle", "RobotModel", "Unicycle", "check_policy_robot", "get",
           "wrap_angle"]
