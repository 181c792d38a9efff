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
    """The key expressions of one fleet. ``camera``: one of several flying cameras -- its
    detections, image and drone pose get keys of their own (``camera/<name>/detections``,
    ``camera/<name>/image``, ``drone/<name>/pose``); None, the one camera of most stacks."""

    fleet: str = "default"
    camera: str | None = None

    def __post_init__(self) -> None:
        _check(self.fleet, "fleet name")
        if self.camera is not None:
            _check(self.camera, "camera name")

    def for_camera(self, camera: str | None) -> "Keys":
        """The same fleet's keys as camera ``camera`` (None: the single camera's) sees them."""
        return Keys(self.fleet, camera)

    @property
    def _cam(self) -> str:
        return "" if self.camera is None else f"/{self.camera}"

    @staticmethod
    def valid_name(name: str) -> bool:
        """Whether ``name`` can be a key chunk (a fleet, a service, an e-stop source)."""
        return bool(_NAME.match(name))

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.fleet}"

    # --- the control path -------------------------------------------------------------------
    @property
    def detections(self) -> str:
        """camera/vision -> controller: :class:`~skyherd.protocol.messages.Detections`."""
        return f"{self.base}/camera{self._cam}/detections"

    @property
    def detections_all(self) -> str:
        """Every named camera's detections (a single camera's ``camera/detections`` is not among them)."""
        return f"{self.base}/camera/*/detections"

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

    def estop(self, source: str, engage: bool = True) -> str:
        """``source`` -> bridge: engage (or release) ``source``'s own e-stop,
        :class:`~skyherd.protocol.messages.EStop`. Who is in the key, not only in the payload, so
        the router's ACL can bind it to a certificate: an operator's stop is released only on
        ``bridge/estop/operator/release``, which only operators may put."""
        return f"{self.base}/bridge/estop/{_check(source, 'e-stop source')}/{'engage' if engage else 'release'}"

    @property
    def estop_all(self) -> str:
        return f"{self.base}/bridge/estop/*/*"

    @property
    def acks(self) -> str:
        """bridge -> observers: :class:`~skyherd.protocol.messages.CommandAck` per accepted batch."""
        return f"{self.base}/bridge/ack"

    # --- world and telemetry ----------------------------------------------------------------
    @property
    def drone_pose(self) -> str:
        return f"{self.base}/drone{self._cam}/pose"

    @property
    def drone_pose_all(self) -> str:
        """Every named camera's drone pose."""
        return f"{self.base}/drone/*/pose"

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
        return f"{self.base}/camera{self._cam}/image"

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


def status_service_of(key: str) -> str | None:
    """The service a ``.../status/<service>`` key speaks for (None: not a status key). A health
    report counts only for the service its key names: under the ACL a service may publish its
    own status key alone, so a report naming another service is forged (an attack kept a frozen
    controller from being restarted with one)."""
    head, _, name = key.rpartition("/")
    return name if head.endswith("/status") and name else None


def camera_of(key: str) -> str | None:
    """The camera name in a ``.../camera/<name>/detections`` (or ``/image``) or
    ``.../drone/<name>/pose`` key, None for a single camera's key or another key."""
    m = re.search(r"/(?:camera/([A-Za-z0-9_\-]+)/(?:detections|image)|drone/([A-Za-z0-9_\-]+)/pose)$", key)
    return (m.group(1) or m.group(2)) if m else None


def service_role(service: str) -> tuple[str, str | None]:
    """``camera-west`` -> ``("camera", "west")``: the per-camera services of a stack with several
    cameras are named ``camera-<name>``, ``drone-<name>`` and ``vehicle-<name>``."""
    role, sep, camera = service.partition("-")
    if sep and role in PER_CAMERA and camera:
        return role, camera
    return service, None


PER_CAMERA: tuple[str, ...] = ("camera", "drone", "vehicle")  # one each per flying camera


def estop_of(key: str) -> tuple[str, bool] | None:
    """``(source, engage)`` of a ``.../bridge/estop/<source>/<engage|release>`` key, None if not one."""
    m = re.search(r"/bridge/estop/([A-Za-z0-9_\-]{1,64})/(engage|release)$", key)  # names as long as a payload's
    return (m.group(1), m.group(2) == "engage") if m else None


def robot_id_of(key: str) -> int | None:
    """The robot id in a ``.../robot/<id>/cmd`` key, None if there is none."""
    m = re.search(r"/robot/(-?\d+)/cmd$", key)
    return int(m.group(1)) if m else None
