"""One environment step as a std_msgs/Float64MultiArray: what the bridge publishes on its transition
topic for recording, and what `dmgdp bag2minari` reads back. Torch-free and rclpy-free (the message
class is passed in), so that the bridge, the recorder and the converter share this one layout.

The layout names each field and its length, in order (`layout.dim[i].label` and `.size`):
episode, step, reward, terminated, truncated (one value each), observation, action, next_observation.
Every step carries its own observation and the next one, so an episode reads back complete, its last
observation included, whatever else the recording missed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCALARS = ("episode", "step", "reward", "terminated", "truncated")
VECTORS = ("observation", "action", "next_observation")
FIELDS = SCALARS + VECTORS


class TransitionFormatError(ValueError):
    """A transition message whose layout is not this one."""


@dataclass
class Transition:
    episode: int
    step: int
    reward: float
    terminated: bool
    truncated: bool
    observation: np.ndarray
    action: np.ndarray
    next_observation: np.ndarray


def encode(message_class, dimension_class, t: Transition):
    """A Float64MultiArray (message_class) with its layout (MultiArrayDimension: dimension_class)."""
    vectors = [np.asarray(getattr(t, name), dtype=np.float64).ravel() for name in VECTORS]
    scalars = [float(t.episode), float(t.step), float(t.reward), float(t.terminated), float(t.truncated)]
    msg = message_class(data=scalars + [float(v) for vector in vectors for v in vector])
    sizes = [1] * len(SCALARS) + [len(v) for v in vectors]
    msg.layout.dim = [dimension_class(label=name, size=size, stride=size) for name, size in zip(FIELDS, sizes)]
    return msg


def decode(msg) -> Transition:
    """Any object with .layout.dim (label, size) and .data, e.g. a deserialised message."""
    labels = [d.label for d in msg.layout.dim]
    if labels != list(FIELDS):
        raise TransitionFormatError(f"a transition's layout names {labels}, expected {list(FIELDS)}")
    sizes = [int(d.size) for d in msg.layout.dim]
    data = np.asarray(msg.data, dtype=np.float64)
    if any(s != 1 for s in sizes[:len(SCALARS)]) or sum(sizes) != len(data):
        raise TransitionFormatError(f"a transition's layout sizes {sizes} do not fit its {len(data)} values")
    fields, start = {}, 0
    for name, size in zip(FIELDS, sizes):
        fields[name] = data[start:start + size]
        start += size
    return Transition(episode=int(fields["episode"][0]), step=int(fields["step"][0]), reward=float(fields["reward"][0]),
                      terminated=bool(fields["terminated"][0]), truncated=bool(fields["truncated"][0]),
                      observation=fields["observation"], action=fields["action"],
                      next_observation=fields["next_observation"])
