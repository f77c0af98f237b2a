"""Real DDS for the tests: nodes as subprocesses, a test-side rclpy probe, loopback-only discovery."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from dmgdp_ros.processes import stop_process

BIN = Path(sys.executable).parent
# Every test session gets a DDS domain of its own, on loopback only: no DDS traffic leaves this machine.
ROS_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(10 + os.getpid() % 90)}


def ros_environment(extra: dict | None = None) -> dict:
    return dict(os.environ, **ROS_ENV, OMP_NUM_THREADS="1", **(extra or {}))


def torch_blocker(folder: Path) -> Path:
    """A folder to put first on PYTHONPATH: `import torch` there fails loudly, so a process that
    serves with it on its path proves it never imports torch."""
    package = folder / "torch"
    package.mkdir(parents=True, exist_ok=True)
    # ModuleNotFoundError named "torch", as on a machine without it
    (package / "__init__.py").write_text(
        'raise ModuleNotFoundError("torch must not be imported by this process", name="torch")\n')
    return folder


class NodeProcess:
    """A console-script node started as its own process; its log goes to a file for the failure message."""

    def __init__(self, executable: str, ros_args: list[str], log: Path, env: dict | None = None,
                 args: list[str] | None = None):
        self.log_path = log
        self._log = open(log, "w")
        command = [str(BIN / executable), *(args or [])]
        if ros_args:
            command += ["--ros-args", *ros_args]
        self.proc = subprocess.Popen(command, stdout=self._log, stderr=subprocess.STDOUT, env=env or ros_environment())

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig=signal.SIGINT, timeout: float = 10.0) -> int:
        code = stop_process(self.proc, sig, timeout)
        self._log.close()
        return code


def params(**values) -> list[str]:
    out = []
    for name, value in values.items():
        if isinstance(value, (list, tuple)):
            value = "[" + ",".join(str(v) for v in value) + "]"
        out += ["-p", f"{name}:={value}"]
    return out


def spin_until(node, condition, timeout: float) -> bool:
    import rclpy

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        rclpy.spin_once(node, timeout_sec=0.02)
    return condition()
