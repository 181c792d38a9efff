"""Where ROS 2 lives for skyherd, without importing it.

The ROS 2 wheels from PyPI (``ros-rclpy`` ...) install a ``.pth`` that re-executes every Python
process of their environment with ``LD_LIBRARY_PATH`` set (start-up 9 -> 36 ms). So ``make ros2``
puts them in an environment of their own, ``.venv-ros2``, which sees skyherd and its
dependencies through a path file into the main one; only the processes that speak ROS 2 (the
robot adapter, the ROS 2 simulated fleet, a camera on a ROS 2 image topic) run there, and the
rest of the stack never pays for it. ``pip install -e '.[ros2]'`` into the main environment works
too, at that cost for every process.

Nothing here imports rclpy: the main stack finds the interpreter, the services re-execute under
it when they need to.
"""

from __future__ import annotations

import importlib.util
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

ROS_VENV = ".venv-ros2"
INSTALL_HINT = ("ROS 2 support is not installed: `make ros2` (a separate environment, .venv-ros2) or "
                "`pip install -e '.[ros2]'`")
DISCOVERY = ("localhost", "subnet", "off", "system_default")
_REEXEC = "SKYHERD_ROS2_REEXEC"  # set in a process re-executed under the ROS 2 interpreter


def stop_ros_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, wait_s: float = 10.0) -> None:
    """Stop a ROS 2 process with ``sig`` so that it leaves DDS cleanly; SIGKILL only if it does
    not within ``wait_s``. A killed Fast DDS participant leaves its shared-memory segments in
    /dev/shm, and with hundreds there (a day of benchmark runs) later participants on the
    machine missed each other now and then (the bench's floor heard nothing in 2 of 6 runs)."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _project_root() -> Path:
    return Path(__file__).resolve().parents[1]


def ros2_python() -> str | None:
    """The interpreter that can import rclpy: ``$SKYHERD_ROS2_PYTHON``, this one if it can, or
    the project's ``.venv-ros2``; None when there is none."""
    explicit = os.environ.get("SKYHERD_ROS2_PYTHON")
    if explicit:
        return explicit
    if importlib.util.find_spec("rclpy") is not None:
        return sys.executable
    candidate = _project_root() / ROS_VENV / "bin" / "python"
    return str(candidate) if candidate.exists() else None


def require_ros2(module: str, argv: list[str] | None) -> None:
    """Return if rclpy imports here; else re-execute ``python -m module argv`` under the ROS 2
    interpreter; else exit with how to install it."""
    if importlib.util.find_spec("rclpy") is not None:
        return
    python = ros2_python()
    # Not realpath: every venv's python links to the same interpreter; the venv is what differs.
    # The marker stops a loop when that interpreter cannot import rclpy either.
    if python is None or os.environ.get(_REEXEC) or os.path.abspath(python) == os.path.abspath(sys.executable):
        raise SystemExit(f"skyherd: {INSTALL_HINT}")
    args = sys.argv[1:] if argv is None else list(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os.environ[_REEXEC] = "1"
    os.execv(python, [python, "-m", module, *args])


def apply_discovery(domain_id: int | None, discovery: str | None) -> None:
    """Set ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE`` before rclpy is imported (it
    reads them once). Unset flags leave the environment as the user set it."""
    if domain_id is not None:
        if not 0 <= domain_id <= 232:
            raise SystemExit(f"skyherd: --domain-id must be 0..232, got {domain_id}")
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    if discovery is not None:
        if discovery not in DISCOVERY:
            raise SystemExit(f"skyherd: --discovery must be one of {', '.join(DISCOVERY)}, got {discovery!r}")
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery.upper()


def private_domain_id() -> int:
    """A domain id for a stack of its own (``skyherd run``, tests): 1..100 (0 is everybody's)."""
    return random.randint(1, 100)


def add_ros_args(parser) -> None:
    g = parser.add_argument_group("ROS 2")
    g.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the environment's, else 0)")
    g.add_argument("--discovery", choices=DISCOVERY, default=None,
                   help="ROS_AUTOMATIC_DISCOVERY_RANGE: localhost keeps discovery on this machine (default: the "
                        "environment's, else ROS's own default, the subnet)")


def spinning_executor(context=None):
    """The executor a skyherd ROS 2 process spins its nodes with: rclpy's events executor
    (``rclpy.experimental``, C++-driven: each message reaches its callback without the Python
    wait-set rebuild of the classic executors) where this rclpy has it, Kilted's does; the
    single-threaded one otherwise. Measured (``skyherd bench ros2``, same machine, same hour):
    the ROS hop's median 1.83 -> 1.0-1.1 ms at 4 robots, 3.81 -> 1.7-1.9 at 20, 11.3 -> 5.2-5.6
    at 100 (the README's table)."""
    import rclpy.executors

    try:
        from rclpy.experimental import EventsExecutor
    except (ImportError, AttributeError):  # an rclpy without it, or built without its extension
        return rclpy.executors.SingleThreadedExecutor(context=context)
    return EventsExecutor(context=context)
