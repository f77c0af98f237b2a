"""DDS helpers and constants for the nodes, the tools that drive them and the tests (rclpy, no torch)."""

from __future__ import annotations

import contextlib
import faulthandler
import os
import threading
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT,
               # rclpy's sensor-data profile: best effort, volatile; its depth is the `depth` given here
               "sensor_data": ReliabilityPolicy.BEST_EFFORT}
WARN_EVERY_S = 5.0  # the nodes' throttle for a warning that repeats


SHUTDOWN_GRACE_S = 5.0  # after a stop, a node's process exits within this even if DDS teardown hangs


@contextlib.contextmanager
def exit_guard(code: int, grace_s: float = SHUTDOWN_GRACE_S):
    """Around a node's teardown: DDS teardown may hang (README, "What it guarantees"), and a stop must
    still end the process. A timer thread exits with `code` after `grace_s`; should the hang hold the
    GIL, so that no Python thread runs, faulthandler's native watchdog writes every thread's stack and
    exits 1 after twice that."""
    guard = threading.Timer(grace_s, os._exit, args=(code,))
    guard.daemon = True
    guard.start()
    faulthandler.dump_traceback_later(2 * grace_s, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        guard.cancel()


def keep_last_qos(reliability: str, depth: int, parameter: str = "qos_reliability") -> QoSProfile:
    """The nodes' topic QoS: KEEP_LAST `depth`, `reliability` one of RELIABILITY (else a ValueError
    naming `parameter`)."""
    if reliability not in RELIABILITY:
        raise ValueError(f"parameter {parameter} must be one of {list(RELIABILITY)}, got {reliability!r}")
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=RELIABILITY[reliability])


def peer_connected(publisher, subscription) -> bool:
    """Both directions matched: a peer's subscription to `publisher`, and a peer's publisher to
    `subscription`. (A publisher that exists in the graph but has not matched yet drops what it
    sends first: the graph count alone is not enough.)"""
    return publisher.get_subscription_count() > 0 and subscription.get_publisher_count() > 0


def wait_for_peer(node, publisher, subscription, timeout_s: float) -> bool:
    """Spin `node` until `peer_connected` (True) or `timeout_s` passes (False)."""
    return spin_until(node, lambda: peer_connected(publisher, subscription), timeout_s)


def spin_until(node, condition, timeout_s: float) -> bool:
    """Spin `node` until `condition()` holds (True) or `timeout_s` passes (False): discovery waits."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        rclpy.spin_once(node, timeout_sec=0.05)
    return True


def make_executor(name: str):
    """The executor a policy node's `executor` parameter names (node_params.EXECUTORS): rclpy's C++
    EventsExecutor ("events") or its SingleThreadedExecutor ("single_threaded")."""
    return {"events": EventsExecutor, "single_threaded": SingleThreadedExecutor}[name]()
