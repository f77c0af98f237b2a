"""Recordings: a rosbag2 (MCAP storage) of a closed-loop run, and `dmgdp bag2minari`, which turns the
bridge's transition topic of such a bag back into a Minari dataset for `dmgdp train`.

The recorder takes each message as rclpy received it (raw CDR, `raw=True`) and `rosbags` writes it
with the message definitions of ROS 2 Jazzy: no hand-written serialisation, and the bag reads back
with rosbag2's own tools (`ros2 bag info`) as with rosbags' reader. Torch-free.
"""

from __future__ import annotations

import importlib
import os
import shutil
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dmgdp_runtime import transition_msg
from dmgdp_runtime.scores import normalized_score, reference_scores

TRANSITION_TYPE = "std_msgs/msg/Float64MultiArray"
# custom_data keys in the bag's metadata.yaml: how the run was made
META_ENV_ID, META_MODEL_SHA256, META_SEED, META_TRANSITION_TOPIC = ("dmgdp.env_id", "dmgdp.model_sha256",
                                                                    "dmgdp.seed", "dmgdp.transition_topic")


class BagError(ValueError):
    """A bag that cannot be read or converted, named with the reason."""


def _message_class(type_name: str):
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class BagRecorder:
    """Subscribes to `topics` ({name: "pkg/msg/Type"}) in this process and writes every message into a
    rosbag2 at `path` (written under `path`.partial, renamed when closed: a bag is whole or absent).
    The receive time (system clock, ns) is each message's bag timestamp, as `ros2 bag record` does.
    With `gate_topic`, that topic is subscribed to only once every other one has a matched publisher:
    a publisher that waits for a subscriber on it (the bridge) then starts with everything recorded.
    Discovery runs on each side on its own, and a writer sends only to the readers it has matched, so
    `gate_when` ((type name, topic, predicate)) holds the gate until a message on that topic (not
    recorded) passes the predicate too: the publishers' own word that they have matched us."""

    def __init__(self, path: str | Path, topics: dict[str, str], custom_data: dict[str, str] | None = None,
                 gate_topic: str | None = None, gate_when: tuple[str, str, Callable] | None = None):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"bag {self.path} already exists")
        # written in a folder beside it, then moved: rosbags names the storage file after the bag
        self._partial = self.path.with_name(self.path.name + ".partial")
        shutil.rmtree(self._partial, ignore_errors=True)
        self._partial.mkdir(parents=True)
        self._writer = Writer(self._partial / self.path.name, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, str(value))
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self.counts: Counter[str] = Counter()
        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self._node = rclpy.create_node("dmgdp_bag_recorder", context=self._context)
        self._qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._topics = dict(topics)
        self._gate = gate_topic
        self.subscriptions = {}
        for topic in self._topics:
            if topic != gate_topic:
                self._subscribe(topic)
        self._publishers_ready = threading.Event()
        if gate_when is None:
            self._publishers_ready.set()
        else:
            type_name, topic, predicate = gate_when
            self._gate_subscription = self._node.create_subscription(
                _message_class(type_name), topic, lambda msg: predicate(msg) and self._publishers_ready.set(), 10)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name="bag-recorder", daemon=True)
        self._thread.start()

    def _subscribe(self, topic: str) -> None:
        type_name = self._topics[topic]
        connection = self._writer.add_connection(topic, type_name, typestore=self._typestore)
        self.subscriptions[topic] = self._node.create_subscription(
            _message_class(type_name), topic, lambda data: self._write(connection, topic, data), self._qos, raw=True)

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.05)
            if self._gate is not None and self._gate not in self.subscriptions and self._publishers_ready.is_set() \
                    and all(s.get_publisher_count() > 0 for s in self.subscriptions.values()):
                self._subscribe(self._gate)

    def _drain(self, quiet_s: float = 0.3, limit_s: float = 5.0) -> None:
        """Messages already received but not yet taken would be lost with the node: take them until none
        has come for `quiet_s` (a recorder that lags its publishers holds some when the run ends)."""
        deadline = time.monotonic() + limit_s
        written, quiet_since = sum(self.counts.values()), time.monotonic()
        while time.monotonic() - quiet_since < quiet_s and time.monotonic() < deadline:
            self._executor.spin_once(timeout_sec=0.02)
            if sum(self.counts.values()) != written:
                written, quiet_since = sum(self.counts.values()), time.monotonic()

    def _write(self, connection, topic: str, data: bytes) -> None:
        self._writer.write(connection, time.time_ns(), data)
        self.counts[topic] += 1

    def wait_for(self, counts: dict[str, int], timeout_s: float) -> None:
        """Until each topic has at least its count of messages written (what its publisher says it sent),
        or timeout."""
        deadline = time.monotonic() + timeout_s
        while any(self.counts[t] < n for t, n in counts.items()) and time.monotonic() < deadline:
            time.sleep(0.02)

    def close(self, keep: bool = True) -> None:
        """Take what has arrived, stop, and write the bag's index and metadata; the bag appears under its
        name only now."""
        self._stop.set()
        self._thread.join()
        self._drain()
        self._executor.shutdown()
        self._node.destroy_node()
        self._context.try_shutdown()
        self._writer.close()
        if keep:
            os.replace(self._partial / self.path.name, self.path)
        shutil.rmtree(self._partial, ignore_errors=True)


def read_transitions(bag: str | Path, topic: str | None = None) -> tuple[list[transition_msg.Transition], dict]:
    """The bag's transitions in the order they were recorded, and its custom metadata."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    path = Path(bag)
    if not (path / "metadata.yaml").is_file():
        raise BagError(f"{path} is not a rosbag2 directory (no metadata.yaml)")
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        with Reader(path) as reader:
            custom = dict(reader.storage.metadata.custom or {})  # rosbags has no public accessor
            topic = topic or custom.get(META_TRANSITION_TOPIC)
            if not topic:
                raise BagError(f"bag {path} names no transition topic; pass --topic")
            connections = [c for c in reader.connections if c.topic == topic]
            if not connections:
                raise BagError(f"bag {path} has no topic {topic} (it has {sorted(c.topic for c in reader.connections)})")
            if connections[0].msgtype != TRANSITION_TYPE:
                raise BagError(f"topic {topic} holds {connections[0].msgtype}, not {TRANSITION_TYPE}")
            transitions = [transition_msg.decode(typestore.deserialize_cdr(raw, TRANSITION_TYPE))
                           for _, _, raw in reader.messages(connections=connections)]
    except BagError:
        raise
    except Exception as exc:  # rosbags' own error types for truncated or foreign files
        raise BagError(f"bag {path} could not be read: {type(exc).__name__}: {exc}") from None
    return transitions, custom


def episodes_from_transitions(transitions: list[transition_msg.Transition]) -> list[dict]:
    """Group by episode and check each one: steps 0, 1, ... without a gap, each observation the previous
    step's next observation. An episode that ends without termination or truncation (the run stopped,
    or the policy failed to answer) is kept, its last step marked truncated."""
    by_episode: dict[int, list] = {}
    for t in transitions:
        by_episode.setdefault(t.episode, []).append(t)
    episodes = []
    for number in sorted(by_episode):
        steps = sorted(by_episode[number], key=lambda t: t.step)
        if [t.step for t in steps] != list(range(len(steps))):
            raise BagError(f"episode {number}: steps {[t.step for t in steps][:10]}... are not 0, 1, ... "
                           f"(the recording lost or repeated transitions)")
        for a, b in zip(steps, steps[1:]):
            if not np.array_equal(a.next_observation, b.observation) or a.terminated or a.truncated:
                raise BagError(f"episode {number}: step {b.step} does not continue step {a.step}")
        truncations = [t.truncated for t in steps]
        if not (steps[-1].terminated or steps[-1].truncated):
            truncations[-1] = True
        episodes.append({
            "episode": number,
            "observations": np.asarray([t.observation for t in steps] + [steps[-1].next_observation]),
            "actions": np.asarray([t.action for t in steps]),
            "rewards": np.asarray([t.reward for t in steps]),
            "terminations": np.asarray([t.terminated for t in steps]),
            "truncations": np.asarray(truncations)})
    return episodes


def bag_to_minari(bag: str | Path, dataset_id: str, env_id: str | None = None, topic: str | None = None,
                  root: str | os.PathLike | None = None) -> dict:
    """`dmgdp bag2minari`: every recorded episode into a Minari dataset, reference scores in its
    metadata when the environment has them."""
    import gymnasium as gym  # the [sim] extra
    import minari
    from minari.data_collector import EpisodeBuffer

    from .collect import _datasets_root, written_whole

    transitions, custom = read_transitions(bag, topic)
    env_id = env_id or custom.get(META_ENV_ID)
    if not env_id:
        raise BagError(f"bag {bag} names no environment; pass --env")
    episodes = episodes_from_transitions(transitions)
    if not episodes:
        raise BagError(f"bag {bag} holds no transitions")
    env = gym.make(env_id)
    try:
        obs_dim, act_dim = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
        shapes = {(e["observations"].shape[1], e["actions"].shape[1]) for e in episodes}
        if shapes != {(obs_dim, act_dim)}:
            raise BagError(f"the recorded obs/act dims {sorted(shapes)} are not {env_id}'s {(obs_dim, act_dim)}")
        buffers = [EpisodeBuffer(id=i, observations=e["observations"].astype(env.observation_space.dtype),
                                 actions=e["actions"].astype(env.action_space.dtype), rewards=e["rewards"],
                                 terminations=e["terminations"], truncations=e["truncations"])
                   for i, e in enumerate(episodes)]
        ref = reference_scores(env_id)
        with _datasets_root(root):
            if dataset_id in minari.list_local_datasets():
                raise FileExistsError(f"dataset {dataset_id} already exists under "
                                      f"{os.environ.get('MINARI_DATASETS_PATH')}")
        with written_whole(dataset_id, root):
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env, eval_env=env, algorithm_name=f"closed-loop recording {Path(bag).name}",
                ref_min_score=ref[0] if ref else None, ref_max_score=ref[1] if ref else None,
                description=f"{env_id}, recorded over ROS 2 by dmgdp closed-loop --record-bag "
                            f"(model sha256 {custom.get(META_MODEL_SHA256, 'unknown')})",
                author="dmgdp", author_email="dmgdp@localhost", code_permalink="https://localhost/dmgdp")
    finally:
        env.close()
    returns = [float(e["rewards"].sum()) for e in episodes]
    summary = {"dataset_id": dataset_id, "env_id": env_id, "episodes": len(episodes),
               "transitions": int(sum(len(e["actions"]) for e in episodes)), "returns": returns,
               "return_mean": float(np.mean(returns))}
    if ref:
        summary["normalized_score_mean"] = normalized_score(summary["return_mean"], ref)
    return summary
