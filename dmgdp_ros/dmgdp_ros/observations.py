"""Turning incoming messages into the model's observation vector (numpy only, no ROS state)."""

from __future__ import annotations

import numpy as np

JOINT_STATE_FIELDS = ("position", "velocity", "effort")


class MalformedObservation(ValueError):
    """A message that cannot be read as an observation (wrong length, missing joints, ...)."""


def joint_rows(index: dict[str, int], joints: list[str], what: str) -> list[int]:
    """The rows of `joints` in a JointState whose names map to rows as `index`; `what` names the
    message in the error when some are missing."""
    missing = [j for j in joints if j not in index]
    if missing:
        raise MalformedObservation(f"{what} lacks joints {missing}")
    return [index[j] for j in joints]


def from_multi_array(msg) -> np.ndarray:
    return np.asarray(msg.data, dtype=np.float64)


class JointStateReader:
    """sensor_msgs/JointState -> [field_1 of joint_1..joint_n, field_2 of joint_1..joint_n, ...].

    The joint order is the model's (the `joint_names` parameter), not the message's: drivers publish
    joints in whatever order they like, so every message is reindexed by name."""

    def __init__(self, joint_names: list[str], fields: list[str], hold_joints: list[str] | None = None):
        if not joint_names:
            raise ValueError("observation_type joint_state needs the joint_names parameter (the model's joint order)")
        unknown = [f for f in fields if f not in JOINT_STATE_FIELDS]
        if unknown or not fields:
            raise ValueError(f"joint_state_fields must be a non-empty list of {JOINT_STATE_FIELDS}, got {fields}")
        for what, names in (("joint_names", joint_names), ("joint_state_fields", fields)):
            repeated = sorted({n for n in names if list(names).count(n) > 1})
            if repeated:
                raise ValueError(f"{what} names {repeated} more than once")
        self.joint_names, self.fields = list(joint_names), list(fields)
        # the commanded joints, whose measured positions a hold_measured safe action sends
        self.hold_joints = list(hold_joints if hold_joints is not None else joint_names)
        self.measured_positions: np.ndarray | None = None  # the last message's, in hold_joints order

    @property
    def size(self) -> int:
        return len(self.joint_names) * len(self.fields)

    def __call__(self, msg) -> np.ndarray:
        index = {name: i for i, name in enumerate(msg.name)}
        if len(index) != len(msg.name):
            repeated = sorted({n for n in msg.name if list(msg.name).count(n) > 1})
            raise MalformedObservation(f"joint_state names joints {repeated} more than once")
        rows = joint_rows(index, self.joint_names, "joint_state")
        parts = []
        for field in self.fields:
            values = getattr(msg, field)
            if len(values) != len(msg.name):
                raise MalformedObservation(f"joint_state has {len(msg.name)} names but {len(values)} {field} values")
            parts.append(np.asarray(values, dtype=np.float64)[rows])
        if len(msg.position) == len(msg.name) and all(j in index for j in self.hold_joints):
            positions = np.asarray(msg.position, dtype=np.float64)[[index[j] for j in self.hold_joints]]
            if np.isfinite(positions).all():
                self.measured_positions = positions
        return np.concatenate(parts)
