"""Starting and stopping nodes as subprocesses: children that cannot outlive their parent, and the
stop a terminal would send (then SIGKILL)."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys

_PR_SET_PDEATHSIG = 1
DOMAIN_ENV = "DMGDP_ROS_DOMAIN_ID"  # pins the domain of the closed loop and the benchmarks


def loopback_ros_env(base: int = 100, span: int = 100) -> dict[str, str]:
    """os.environ for processes that talk DDS on this machine only: discovery on loopback and a domain
    of their own ($DMGDP_ROS_DOMAIN_ID, else base + pid % span), so concurrent runs do not cross-talk."""
    domain = os.environ.get(DOMAIN_ENV) or str(base + os.getpid() % span)
    return dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=domain, OMP_NUM_THREADS="1")


def _die_with_parent(parent: int):
    """preexec_fn: the kernel sends this child SIGTERM when its parent dies, even by SIGKILL (Linux)."""
    def set_up() -> None:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)
    return set_up


def start_child(command: list[str], **popen_kwargs) -> subprocess.Popen:
    """Popen whose process is stopped (SIGTERM, a clean stop for rclpy nodes) when this process dies."""
    if sys.platform.startswith("linux"):
        popen_kwargs["preexec_fn"] = _die_with_parent(os.getpid())
    return subprocess.Popen(command, **popen_kwargs)


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
    """Send `sig` (a clean stop for rclpy nodes), kill after `timeout` s; the exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
