"""DDS helpers and constants for the nodes, the tools that drive them and the tests (rclpy, no torch)."""

from __future__ import annotations

import time

import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT,
               # rclpy's sensor-data profile: best effort, volatile; its depth is the `depth` given here
               "sensor_data": ReliabilityPolicy.BEST_EFFORT}
WARN_EVERY_S = 5.0  # the nodes' throttle for a warning that repeats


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
