"""Every Zenoh key expression skyherd uses, rooted at ``skyherd/<fleet>/``.

A fleet name lets two formations share one Zenoh network. Nothing else in the project spells a
key; services ask this module.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "skyherd"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


def _check(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_' or '-' (it becomes a key chunk)")
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one fleet."""

    fleet: str = "default"

    def __post_init__(self) -> None:
        _check(self.fleet, "fleet name")

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.fleet}"

    # --- the control path -------------------------------------------------------------------
    @property
    def detections(self) -> str:
        """camera/vision -> controller: :class:`~skyherd.protocol.messages.Detections`."""
        return f"{self.base}/camera/detections"

    @property
    def commands(self) -> str:
        """controller -> bridge: :class:`~skyherd.protocol.messages.CommandBatch`."""
        return f"{self.base}/controller/commands"

    def robot_cmd(self, robot_id: int) -> str:
        """bridge -> one robot's transport: :class:`~skyherd.protocol.messages.VelocityCommand`."""
        return f"{self.base}/robot/{int(robot_id)}/cmd"

    @property
    def robot_cmd_all(self) -> str:
        return f"{self.base}/robot/*/cmd"

    @property
    def estop(self) -> str:
        """anyone -> bridge: :class:`~skyherd.protocol.messages.EStop`."""
        return f"{self.base}/bridge/estop"

    @property
    def acks(self) -> str:
        """bridge -> observers: :class:`~skyherd.protocol.messages.CommandAck` per accepted batch."""
        return f"{self.base}/bridge/ack"

    # --- world and telemetry ----------------------------------------------------------------
    @property
    def drone_pose(self) -> str:
        return f"{self.base}/drone/pose"

    @property
    def truth(self) -> str:
        """Simulated fleet ground truth. Only the simulated camera and telemetry read it."""
        return f"{self.base}/sim/truth"

    @property
    def controller_telemetry(self) -> str:
        return f"{self.base}/controller/telemetry"

    @property
    def camera_image(self) -> str:
        """camera -> observers: :class:`~skyherd.protocol.messages.Image`, JPEG, at a display rate."""
        return f"{self.base}/camera/image"

    @property
    def target(self) -> str:
        """The controller's queryable: the :class:`~skyherd.protocol.messages.Target` in use."""
        return f"{self.base}/controller/target"

    @property
    def target_set(self) -> str:
        """anyone -> controller: a new :class:`~skyherd.protocol.messages.Target` to drive to."""
        return f"{self.base}/controller/target/set"

    # --- health -----------------------------------------------------------------------------
    def liveliness(self, service: str) -> str:
        return f"{self.base}/alive/{_check(service, 'service name')}"

    @property
    def liveliness_all(self) -> str:
        return f"{self.base}/alive/*"

    def status(self, service: str) -> str:
        """A service's periodic :class:`~skyherd.protocol.messages.ServiceHealth`."""
        return f"{self.base}/status/{_check(service, 'service name')}"

    @property
    def status_all(self) -> str:
        return f"{self.base}/status/*"


def robot_id_of(key: str) -> int | None:
    """The robot id in a ``.../robot/<id>/cmd`` key, None if there is none."""
    m = re.search(r"/robot/(-?\d+)/cmd$", key)
    return int(m.group(1)) if m else None
