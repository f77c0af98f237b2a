"""An observation assembled from several topics (numpy only, no ROS state).

A robot's state is rarely one message: HalfCheetah's observation holds the root's height and angle
(odometry) besides the joints. Each source is declared by one string,

    "TOPIC TYPE FIELD [FIELD ...]"

    "/joint_states sensor_msgs/JointState position[hip,knee] velocity[hip,knee]"
    "/odom nav_msgs/Odometry pose.pose.position.z twist.twist.linear.x"
    "/imu sensor_msgs/Imu angular_velocity.y"
    "/extra std_msgs/Float64MultiArray data[0,2]"

A FIELD is a dotted attribute path to a number, or to a sequence with a selector: joint names for a
JointState's position / velocity / effort (reordered by name), indices otherwise, no selector for the
whole sequence. The model's observation is the fields in the order declared, source after source.

Synchronisation (message_filters is not on PyPI, so this is a small one of its own): the first source
triggers; each of the others contributes its latest message, which must be younger than `max_age_s`
(on the node's steady clock) and, when every message carries a header stamp, within `slop_s` of the
trigger's stamp. Otherwise the observation is missing (`StaleSource`): nothing is served and the
watchdog takes over, as for a missing single-topic observation.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .observations import MalformedObservation, joint_rows

SOURCE_TYPES = ("sensor_msgs/JointState", "nav_msgs/Odometry", "sensor_msgs/Imu", "std_msgs/Float64MultiArray")
_FIELD = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)(?:\[([^\]]*)\])?$")
_JOINT_FIELDS = ("position", "velocity", "effort")


class StaleSource(MalformedObservation):
    """A source without a message young enough (or close enough in stamp) to the trigger's."""


@dataclass(frozen=True)
class Field:
    path: tuple[str, ...]
    selector: tuple[str, ...] | None  # joint names, or indices as strings; None: a number or the whole sequence

    def read(self, msg) -> np.ndarray:
        value = msg
        for name in self.path:
            value = getattr(value, name)
        if self.selector is None:
            return np.atleast_1d(np.asarray(value, dtype=np.float64))
        values = np.asarray(value, dtype=np.float64)
        if self.path[-1] in _JOINT_FIELDS and hasattr(msg, "name"):
            index = {name: i for i, name in enumerate(msg.name)}
            rows = joint_rows(index, list(self.selector), f"{'.'.join(self.path)}: the message")
        else:
            rows = [int(i) for i in self.selector]
        if values.size <= max(rows):
            raise MalformedObservation(f"{'.'.join(self.path)} has {values.size} values, the selector needs "
                                       f"index {max(rows)}")
        return values[rows]


@dataclass(frozen=True)
class Source:
    topic: str
    type_name: str
    fields: tuple[Field, ...]

    def read(self, msg) -> np.ndarray:
        try:
            return np.concatenate([f.read(msg) for f in self.fields])
        except (AttributeError, TypeError, ValueError) as exc:
            if isinstance(exc, MalformedObservation):
                raise
            raise MalformedObservation(f"{self.topic}: {exc}") from None


def parse_source(spec: str) -> Source:
    """One `observation_sources` entry; a ValueError naming what is wrong."""
    parts = spec.split()
    if len(parts) < 3:
        raise ValueError(f"observation_sources entry {spec!r}: need 'TOPIC TYPE FIELD [FIELD ...]'")
    topic, type_name, *fields = parts
    if type_name not in SOURCE_TYPES:
        raise ValueError(f"observation_sources entry {spec!r}: type must be one of {list(SOURCE_TYPES)}")
    parsed = []
    for text in fields:
        match = _FIELD.match(text)
        if match is None:
            raise ValueError(f"observation_sources entry {spec!r}: cannot read field {text!r}")
        path, selector = tuple(match.group(1).split(".")), match.group(2)
        items = None if selector is None else tuple(s.strip() for s in selector.split(",") if s.strip())
        joint_selector = type_name == "sensor_msgs/JointState" and path[-1] in _JOINT_FIELDS
        if items is not None and not joint_selector and not all(i.isdigit() for i in items):
            raise ValueError(f"observation_sources entry {spec!r}: {text!r} selects by index: integers only")
        parsed.append(Field(path, items))
    return Source(topic, type_name, tuple(parsed))


def _stamp_s(msg) -> float | None:
    header = getattr(msg, "header", None)
    if header is None or (header.stamp.sec == 0 and header.stamp.nanosec == 0):
        return None
    return header.stamp.sec + header.stamp.nanosec * 1e-9


class ObservationAssembler:
    """The latest reading of each source; `assemble` at the trigger's (source 0's) arrival."""

    def __init__(self, sources: list[Source], max_age_s: float, slop_s: float):
        if not sources:
            raise ValueError("observation_sources needs at least one source")
        topics = [s.topic for s in sources]
        repeated = sorted({t for t in topics if topics.count(t) > 1})
        if repeated:
            raise ValueError(f"observation_sources names topics {repeated} more than once")
        self.sources, self.max_age_s, self.slop_s = sources, max_age_s, slop_s
        self._latest: list[tuple[np.ndarray, float | None, float] | None] = [None] * len(sources)

    def update(self, index: int, msg, now_s: float) -> None:
        """Read source `index`'s message (MalformedObservation if it cannot be read)."""
        self._latest[index] = (self.sources[index].read(msg), _stamp_s(msg), now_s)

    def assemble(self, now_s: float) -> np.ndarray:
        trigger = self._latest[0]
        if trigger is None:
            raise StaleSource(f"no message yet on {self.sources[0].topic}")
        parts = []
        for source, latest in zip(self.sources, self._latest):
            if latest is None:
                raise StaleSource(f"no message yet on {source.topic}")
            values, stamp, received = latest
            if now_s - received > self.max_age_s:
                raise StaleSource(f"{source.topic}: its latest message is {now_s - received:.3f} s old "
                                  f"(max_source_age_s {self.max_age_s})")
            if stamp is not None and trigger[1] is not None and abs(stamp - trigger[1]) > self.slop_s:
                raise StaleSource(f"{source.topic}: stamp {abs(stamp - trigger[1]):.3f} s from the trigger's "
                                  f"(sync_slop_s {self.slop_s})")
            parts.append(values)
        return np.concatenate(parts)

    def reset(self) -> None:
        self._latest = [None] * len(self.sources)
