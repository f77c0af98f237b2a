"""policy_node: serves an exported DMGDP policy on ROS 2 topics, as a managed (lifecycle) node.

    ros2 run dmgdp_ros policy_node --ros-args -p model_path:=policy.onnx        (ROS install)
    policy_node --ros-args -p model_path:=policy.onnx                           (pip install)

Lifecycle (ros2/demos lifecycle_py): configure loads the model, checks it against itself and warms
it up; activate arms the node, which then acts; deactivate, cleanup, shutdown and SIGINT / SIGTERM
publish the safe action first. `autostart` (default true) configures and activates at start, so the
node runs without a lifecycle manager.

Observations (std_msgs/Float64MultiArray or sensor_msgs/JointState) in, actions
(std_msgs/Float64MultiArray, what ros2_control's forward_command_controller takes) out.
Nothing malformed, non-finite or stale reaches the action topic: bad observations are dropped and
counted, a non-finite action is never published, every action passes the command limits
(`safety.CommandLimits`). When valid observations stop for longer than `observation_timeout_s`, the
watchdog (steady time, a thread of its own: neither a stopped /clock nor a stuck
inference silences it) disarms the node and repeats the safe action at the command rate until
`~/enable` arms it again (or, with `auto_resume`, until observations return). `~/reset` starts a new
episode. `~/load_model` (or a `model_path` set) swaps in another model, loaded in a worker thread
while the node keeps serving. Only numpy and onnxruntime do the work here (through `export.runtime`): never torch.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
import time
from collections import Counter

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rcl_interfaces.srv import SetParameters
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, State, TransitionCallbackReturn
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future
from std_msgs.msg import Header
from std_srvs.srv import SetBool, Trigger

from dmgdp_core.dds import RELIABILITY, SHUTDOWN_GRACE_S, WARN_EVERY_S, exit_guard, keep_last_qos
from dmgdp_core.goals import DESIRED_GOAL
from export.runtime import OUT_OF_BOUNDS, ModelError, PolicyRuntime

from .observations import OBSERVATION_TYPES, JointStateReader, from_multi_array
from .robot import MAX_RATE_HZ, NOT_ACTIVE, Robot
from .safety import SAFE_ACTIONS, CommandLimits
from .sources import ObservationAssembler, parse_source

MODES = ("event", "timer")
ACTION_TYPES = ("float64_multi_array", "joint_trajectory")
ACTION_QOS = ("reliable", "best_effort")
MAX_QOS_DEPTH = 1000
MAX_PERIOD_S = 3600.0
WATCHDOG_TICK_S = 0.01  # the watchdog's resolution (steady time), at most timeout / 5
ROBOT_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")  # one ROS namespace token

# name: (default, type, description). Only model_path and model_sha256 may change while the node runs.
PARAMETERS = {
    "model_path": ("", ParameterType.PARAMETER_STRING,
                   "exported DMGDP policy (.onnx); set at runtime to swap models (checked for compatibility)"),
    "robots": ([], ParameterType.PARAMETER_STRING_ARRAY,
               "fleet: one robot per namespace (topics /NAME/observation_topic -> /NAME/action_topic, services "
               "~/NAME/enable and ~/NAME/reset), served by one batched inference; empty: a single robot"),
    "batch_window_s": (0.002, ParameterType.PARAMETER_DOUBLE,
                       "fleet, event mode: how long a robot's new observation may wait for the others' to share "
                       "one inference (at once when every armed robot has one); 0: each robot on its own, >= 0"),
    "model_sha256": ("", ParameterType.PARAMETER_STRING,
                     "when set, the model file's sha256 must equal it (start-up and reloads; the model card lists it)"),
    "autostart": (True, ParameterType.PARAMETER_BOOL,
                  "configure and activate at start; false: wait for a lifecycle manager"),
    "observation_topic": ("observation", ParameterType.PARAMETER_STRING, "topic of the observations"),
    "goal_topic": ("", ParameterType.PARAMETER_STRING,
                   "goal-reaching models: the goal (std_msgs/Float64MultiArray, the model's desired_goal part), "
                   "appended to each observation; no action before the episode's first goal. Empty: none"),
    "action_topic": ("action", ParameterType.PARAMETER_STRING,
                     "topic of the actions (std_msgs/Float64MultiArray), e.g. /<controller>/commands"),
    "observation_type": ("float64_multi_array", ParameterType.PARAMETER_STRING,
                         "float64_multi_array, or joint_state (reordered by joint_names)"),
    "observation_sources": ([], ParameterType.PARAMETER_STRING_ARRAY,
                            "several topics assembled into one observation, 'TOPIC TYPE FIELD [FIELD ...]' each "
                            "(dmgdp_ros/sources.py); the first triggers. Replaces observation_topic and _type"),
    "max_source_age_s": (0.1, ParameterType.PARAMETER_DOUBLE,
                         "observation_sources: the oldest a non-trigger source's message may be, > 0"),
    "sync_slop_s": (0.02, ParameterType.PARAMETER_DOUBLE,
                    "observation_sources: the largest header-stamp difference to the trigger's, > 0"),
    "joint_names": ([], ParameterType.PARAMETER_STRING_ARRAY,
                    "joint_state only: the joints in the order the model expects"),
    "joint_state_fields": (["position", "velocity"], ParameterType.PARAMETER_STRING_ARRAY,
                           "joint_state only: which fields, concatenated in this order"),
    "action_type": ("float64_multi_array", ParameterType.PARAMETER_STRING,
                    "float64_multi_array (forward_command_controller) or joint_trajectory (joint_trajectory_controller: "
                    "one point, time_from_start one command period, so that its cmd_timeout applies)"),
    "action_joint_names": ([], ParameterType.PARAMETER_STRING_ARRAY,
                           "joint_trajectory: the commanded joints in the model's action order (empty: joint_names)"),
    "publish_info": (False, ParameterType.PARAMETER_BOOL,
                     "publish ~/policy_info (diagnostic_msgs/DiagnosticArray) per action: the observation's stamp "
                     "and sequence number, Q value, OOD score, inference time, model sha256"),
    "mode": ("event", ParameterType.PARAMETER_STRING,
             "event: one action per observation; timer: act at rate_hz on the latest new observation"),
    "rate_hz": (50.0, ParameterType.PARAMETER_DOUBLE, f"timer mode: actions per second, in (0, {MAX_RATE_HZ:g}]"),
    "resample": (False, ParameterType.PARAMETER_BOOL,
                 "timer mode: infer again at every tick (new noise) instead of repeating the last action "
                 "until a new observation arrives"),
    "observation_qos": ("reliable", ParameterType.PARAMETER_STRING,
                        f"QoS of the observation subscription: one of {list(RELIABILITY)}"),
    "action_qos": ("reliable", ParameterType.PARAMETER_STRING,
                   f"QoS of the action publisher: one of {list(ACTION_QOS)} (ros2_control subscribes reliably)"),
    "qos_depth": (1, ParameterType.PARAMETER_INTEGER, f"history depth of the observation and action topics, 1..{MAX_QOS_DEPTH}"),
    "observation_timeout_s": (0.5, ParameterType.PARAMETER_DOUBLE,
                              "after this long without a valid observation (steady time), disarm and repeat "
                              "the safe action"),
    "auto_resume": (False, ParameterType.PARAMETER_BOOL,
                    "after a timeout, serve again when observations return (false: wait for ~/enable)"),
    "on_timeout": ("zero", ParameterType.PARAMETER_STRING,
                   "the safe action: zero (velocity / effort), hold_measured (position: the measured joint "
                   "positions, joint_state input) or hold_last (the last action)"),
    "action_min": ([], ParameterType.PARAMETER_DOUBLE_ARRAY,
                   "per-joint command lower limits inside the model's bounds (empty: the model's)"),
    "action_max": ([], ParameterType.PARAMETER_DOUBLE_ARRAY,
                   "per-joint command upper limits inside the model's bounds (empty: the model's)"),
    "max_action_rate": (0.0, ParameterType.PARAMETER_DOUBLE,
                        "slew limit of policy actions in action units per second, >= 0 (0: none)"),
    "out_of_bounds": ("reject", ParameterType.PARAMETER_STRING,
                      "observations outside the model's bounds: reject (drop and count; the watchdog sends the "
                      "safe action), clip (into the bounds, OOD score 0) or allow"),
    "candidates": (0, ParameterType.PARAMETER_INTEGER,
                   "actions sampled per observation; 0 takes the model's K, any other value must equal it"),
    "seed": (0, ParameterType.PARAMETER_INTEGER, "seed of the diffusion noise, >= 0"),
    "threads": (1, ParameterType.PARAMETER_INTEGER, "onnxruntime intra-op threads, 1..the CPU count"),
    "diagnostics_period_s": (1.0, ParameterType.PARAMETER_DOUBLE, "period of /diagnostics, > 0"),
}
RUNTIME_PARAMETERS = ("model_path", "model_sha256")


def _choice(name: str, value: str, choices) -> str:
    if value not in choices:
        raise ValueError(f"parameter {name} must be one of {list(choices)}, got {value!r}")
    return value


def _typed(name: str, value, ptype: int):
    """A parameter value as its declared type, accepting what users write: an integer for a double
    (`rate_hz:=5`), integers in a list of doubles. Anything else is a ValueError naming the parameter."""
    if ptype == ParameterType.PARAMETER_DOUBLE and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if ptype in (ParameterType.PARAMETER_STRING_ARRAY, ParameterType.PARAMETER_DOUBLE_ARRAY) \
            and value is not None and not isinstance(value, str):
        value = list(value)
    expected = {ParameterType.PARAMETER_STRING: str, ParameterType.PARAMETER_DOUBLE: float,
                ParameterType.PARAMETER_INTEGER: int, ParameterType.PARAMETER_BOOL: bool,
                ParameterType.PARAMETER_STRING_ARRAY: list, ParameterType.PARAMETER_DOUBLE_ARRAY: list}[ptype]
    if not isinstance(value, expected) or (isinstance(value, bool) and expected is not bool):
        raise ValueError(f"parameter {name} must be a {expected.__name__}, got {value!r}")
    if ptype == ParameterType.PARAMETER_STRING_ARRAY and not all(isinstance(v, str) for v in value):
        raise ValueError(f"parameter {name} must be a list of strings, got {value!r}")
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY:
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise ValueError(f"parameter {name} must be a list of numbers, got {value!r}")
        value = [float(v) for v in value]
    return value


def _in_range(name: str, value, low, high, open_low: bool = False):
    """value within [low, high] ((low, high] with open_low), finite; else a ValueError naming it."""
    ok = np.isfinite(value) and (value > low if open_low else value >= low) and value <= high
    if not ok:
        raise ValueError(f"parameter {name} must be in {'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
    return value


class PolicyNode(LifecycleNode):
    """States: unconfigured (parameters checked) -> inactive (model loaded, topics up, silent) ->
    active (armed: acts on observations). A robot disarmed while active (by ~/enable or a timeout)
    repeats the safe action at the command rate. One Robot per served robot (`robot.py`)."""

    def __init__(self):
        super().__init__("policy_node")
        try:
            self.p = self._read_parameters()
        except BaseException:
            # Destroy the half-built node now, before main shuts the context down: left to the garbage
            # collector, its DDS participant outlived the context, and one such process spun at full
            # CPU instead of exiting.
            self.destroy_node()
            raise
        self.runtime: PolicyRuntime | None = None
        self.counters: Counter[str] = Counter()  # the node's own: reloads, QoS events (robots count the rest)
        # One lock for what the watchdog's thread shares with the others; never held during inference.
        self.lock = threading.Lock()
        self.active = False
        self.robots: list[Robot] = []
        self._pending: list[Robot] = []  # fleet, event mode: robots whose new observation waits for the batch
        self._entities: list = []
        # The watchdog is a thread of its own on steady time (time.monotonic), not an executor callback:
        # neither a stopped /clock nor a stuck inference can silence it. (rclpy's MultiThreadedExecutor
        # would give it a thread too, but it multiplied the node's round trip: README, "Benchmarks".)
        self._watchdog_stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._loading: str | None = None  # the path the worker thread loads, if one does
        self._loader: threading.Thread | None = None
        self._loaded: tuple | None = None  # what the worker hands over: path, sha256, runtime or None, reason
        self._load_waiters: list[Future] = []  # ~/load_model calls waiting for the load's outcome
        self._load_done = self.create_guard_condition(self._on_model_loaded)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self.create_timer(self.p["diagnostics_period_s"], self._on_diagnostics)

    def _read_parameters(self) -> dict:
        p = {}
        for name, (default, ptype, description) in PARAMETERS.items():
            # dynamic typing: rclpy would refuse `rate_hz:=5` (an integer) with a traceback; _typed accepts
            # it as a rate and refuses what is really of the wrong type with a one-line message
            descriptor = ParameterDescriptor(type=ptype, description=description, dynamic_typing=True,
                                             read_only=name not in RUNTIME_PARAMETERS)
            value = self.declare_parameter(name, default, descriptor).value
            p[name] = default if value is None else _typed(name, value, ptype)
        # A misspelt or retired parameter would otherwise be ignored without a word, its default serving.
        unknown = sorted(set(self._parameter_overrides) - set(self._parameters))
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; this node takes {sorted(PARAMETERS)}")
        for name, choices in (("mode", MODES), ("action_type", ACTION_TYPES), ("on_timeout", SAFE_ACTIONS),
                              ("out_of_bounds", OUT_OF_BOUNDS), ("observation_type", OBSERVATION_TYPES),
                              ("observation_qos", RELIABILITY), ("action_qos", ACTION_QOS)):
            _choice(name, p[name], choices)
        for name, high in (("observation_timeout_s", MAX_PERIOD_S), ("rate_hz", MAX_RATE_HZ),
                           ("max_source_age_s", MAX_PERIOD_S), ("sync_slop_s", MAX_PERIOD_S),
                           ("diagnostics_period_s", MAX_PERIOD_S)):
            _in_range(name, p[name], 0.0, high, open_low=True)
        _in_range("qos_depth", p["qos_depth"], 1, MAX_QOS_DEPTH)
        _in_range("threads", p["threads"], 1, os.cpu_count() or 1)
        _in_range("seed", p["seed"], 0, 2**63 - 1)
        _in_range("candidates", p["candidates"], 0, 1_000_000)
        _in_range("max_action_rate", p["max_action_rate"], 0.0, np.inf)
        _in_range("batch_window_s", p["batch_window_s"], 0.0, MAX_PERIOD_S)
        self._check_robots(p)
        if not p["model_path"]:
            raise ValueError("parameter model_path is required (an exported .onnx policy)")
        if p["action_type"] == "joint_trajectory" and not (p["action_joint_names"] or p["joint_names"]):
            raise ValueError("action_type joint_trajectory needs action_joint_names (or joint_names)")
        if p["on_timeout"] == "hold_measured" and p["observation_type"] != "joint_state":
            raise ValueError("on_timeout hold_measured needs observation_type joint_state (the measured positions)")
        return p

    @staticmethod
    def _check_robots(p: dict) -> None:
        robots = list(p["robots"])
        bad = [name for name in robots if not ROBOT_NAME.fullmatch(name)]
        if bad:
            raise ValueError(f"parameter robots: {bad} are not namespace names (a letter, then letters, digits, _)")
        if len(set(robots)) != len(robots):
            raise ValueError(f"parameter robots names {sorted({n for n in robots if robots.count(n) > 1})} more than once")
        topics = [p["observation_topic"], p["action_topic"], *(spec.split()[0] for spec in p["observation_sources"]
                                                              if spec.split())]
        absolute = [t for t in topics if t.startswith(("/", "~"))]
        if robots and absolute:
            raise ValueError(f"parameter robots: the topics {absolute} must be relative (each robot's are under its "
                             "namespace)")

    # ------------------------------------------------------------------ lifecycle transitions
    def on_configure(self, state: State) -> TransitionCallbackReturn:
        """Load and check the model (a trial inference warms it up), then the robots' topics and services."""
        p = self.p
        try:
            self.runtime = self._load_model(p["model_path"], p["model_sha256"])
            self.action_joints = list(p["action_joint_names"] or p["joint_names"])
            self.goal_dim = self._goal_dim()
            self.limits = CommandLimits(self.runtime.action_low, self.runtime.action_high, p["action_min"],
                                        p["action_max"], p["max_action_rate"])
            if p["action_type"] == "joint_trajectory" and len(self.action_joints) != self.runtime.act_dim:
                raise ValueError(f"action_type joint_trajectory: {len(self.action_joints)} joints, the model has "
                                 f"{self.runtime.act_dim} actions")
            if p["on_timeout"] == "hold_measured" and len(self.action_joints) != self.runtime.act_dim:
                raise ValueError(f"on_timeout hold_measured: {len(self.action_joints)} commanded joints "
                                 f"(action_joint_names, or joint_names), the model has {self.runtime.act_dim} actions")
            # robot i's noise is seeded seed + i: it acts as a single-robot node with that seed would
            self.robots = [Robot(self, name, p["seed"] + i) for i, name in enumerate(p["robots"] or [""])]
        except (ModelError, ValueError) as exc:
            self.runtime, self.robots = None, []
            self.get_logger().fatal(f"cannot configure: {exc}")
            return TransitionCallbackReturn.FAILURE
        self._create_entities()
        fleet = f"{len(self.robots)} robots ({', '.join(p['robots'])}), " if p["robots"] else ""
        self.get_logger().info(
            f"configured: {self.runtime.path} ({self.runtime.provenance['algo']}, obs {self.runtime.obs_dim}, "
            f"act {self.runtime.act_dim}, K = {self.runtime.candidates}) in {p['mode']} mode: {fleet}"
            f"{p['observation_topic']} -> {p['action_topic']}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: State) -> TransitionCallbackReturn:
        with self.lock:
            self.active = True
            for robot in self.robots:
                robot.armed, robot.stale, robot.holding = True, False, False
        self.get_logger().info("active: serving")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: State) -> TransitionCallbackReturn:
        self.stop_serving("deactivated")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: State) -> TransitionCallbackReturn:
        self.destroy_entities()
        self.runtime, self.robots = None, []
        self._wait_for_load("the node was cleaned up while the model loaded")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: State) -> TransitionCallbackReturn:
        self.stop_serving("shutting down")
        self.destroy_entities()
        self._wait_for_load("the node shut down while the model loaded")
        return TransitionCallbackReturn.SUCCESS

    def stop_serving(self, why: str) -> None:
        """Disarm and publish the safe action once per robot (deactivate, shutdown, a stop signal)."""
        with self.lock:
            was_active, self.active = self.active, False
            if was_active:
                for robot in self.robots:
                    robot.stop()
        if was_active:
            self.get_logger().info(f"{why}: published the safe action ({self.p['on_timeout']})")

    # ------------------------------------------------------------------ set-up
    def _load_model(self, path: str, sha256: str = "") -> PolicyRuntime:
        """The runtime checks the file against itself (metadata vs graph, a trial inference that draws
        no noise from the seeded generator) and its sha256; here it is checked against the node."""
        runtime = PolicyRuntime(path, seed=self.p["seed"], threads=self.p["threads"], expect_sha256=sha256 or None,
                                out_of_bounds=self.p["out_of_bounds"])
        if self.p["candidates"] not in (0, runtime.candidates):
            raise ModelError(f"model {path} samples K = {runtime.candidates} candidates per action, "
                             f"the candidates parameter asks for {self.p['candidates']}")
        named = self._named_action_joints()
        if runtime.action_joint_names and named and list(runtime.action_joint_names) != named:
            raise ModelError(f"model {path} commands the joints {list(runtime.action_joint_names)}, in this order; "
                             f"the node commands {named}")
        return runtime

    def _named_action_joints(self) -> list[str]:
        """The joints this node says its actions command: action_joint_names, or joint_names where the
        actions go to joints by name (joint_trajectory, hold_measured)."""
        p = self.p
        by_name = p["action_type"] == "joint_trajectory" or p["on_timeout"] == "hold_measured"
        return list(p["action_joint_names"] or (p["joint_names"] if by_name else []))

    def _wait_for_load(self, why: str) -> None:
        """Cleanup and shutdown: a load in flight finishes (under a second) and is refused."""
        if self._loader is not None:
            self._loader.join()
            self._loader = None
        self._on_model_loaded(refuse=why)
    def make_assembler(self) -> ObservationAssembler | None:
        if not self.p["observation_sources"]:
            return None
        # the assembled length is checked against the model's obs_dim on every observation (a sequence
        # without a selector has no length until a message arrives)
        return ObservationAssembler([parse_source(spec) for spec in self.p["observation_sources"]],
                                    self.p["max_source_age_s"], self.p["sync_slop_s"])

    def make_reader(self):
        if self.p["observation_type"] == "float64_multi_array":
            return from_multi_array
        reader = JointStateReader(list(self.p["joint_names"]), list(self.p["joint_state_fields"]), self.action_joints)
        if reader.size != self.runtime.obs_dim - self.goal_dim:
            raise ValueError(f"{len(reader.joint_names)} joints x {len(reader.fields)} fields = {reader.size} "
                             f"values, the model observes {self.runtime.obs_dim - self.goal_dim} besides its goal")
        return reader

    def _goal_dim(self) -> int:
        """goal_topic: the size of the model's desired_goal, its last observation part (goals.py)."""
        if not self.p["goal_topic"]:
            return 0
        parts = self.runtime.observation_parts
        if not parts or parts[-1][0] != DESIRED_GOAL:
            raise ValueError(f"goal_topic needs a goal-reaching model (its observation ending in {DESIRED_GOAL}); "
                             f"{self.runtime.path} has parts {parts}")
        return parts[-1][1]

    def _create_entities(self) -> None:
        p = self.p
        observation_qos = keep_last_qos(p["observation_qos"], p["qos_depth"], "observation_qos")
        for robot in self.robots:
            robot.create_entities(observation_qos, self.on_incompatible_qos("observation"))
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._entities = [self.diagnostics_pub,
                          # its own group: the call waits for the load (a coroutine), and a waiting callback
                          # holds its group, which must not be the one of the observations
                          self.create_service(SetParameters, "~/load_model", self._on_load_model,
                                              callback_group=MutuallyExclusiveCallbackGroup())]
        if p["robots"]:  # the whole fleet at once, beside each robot's own
            self._entities += [self.create_service(SetBool, "~/enable", self._on_enable_all),
                               self.create_service(Trigger, "~/reset", self._on_reset_all)]
        if p["mode"] == "timer":
            self._entities.append(self.create_timer(1.0 / p["rate_hz"], self._on_timer))
        elif p["robots"] and p["batch_window_s"] > 0:  # one-shot: started by the first robot that waits
            self._batch_timer = self.create_timer(p["batch_window_s"], self._flush)
            self._batch_timer.cancel()
            self._entities.append(self._batch_timer)
        tick = min(p["observation_timeout_s"] / 5.0, WATCHDOG_TICK_S)
        self._watchdog_stop.clear()
        self._watchdog = threading.Thread(target=self._watchdog_loop, args=(tick,), name="watchdog", daemon=True)
        self._watchdog.start()

    def destroy_entities(self) -> None:
        """The topics, services and the watchdog thread (cleanup, shutdown, and a stop before destroy_node)."""
        if self._watchdog is not None:
            self._watchdog_stop.set()
            self._watchdog.join()
            self._watchdog = None
        for entity in self._entities + [e for robot in self.robots for e in robot.entities]:
            destroy = {"Publisher": self.destroy_publisher, "Subscription": self.destroy_subscription,
                       "Timer": self.destroy_timer, "Service": self.destroy_service}[type(entity).__name__]
            destroy(entity)
        self._entities, self._pending = [], []
        for robot in self.robots:
            robot.entities = []

    # ------------------------------------------------------------------ acting
    def request_inference(self, robot: Robot) -> None:
        """Event mode: a robot's new observation. A single robot is served at once; a fleet batches the
        robots whose observations arrive within batch_window_s (at once when every armed robot has one)."""
        if not self.p["robots"] or self.p["batch_window_s"] <= 0:
            self._infer([robot])
            return
        if not self._pending:
            self._batch_timer.reset()
        if robot not in self._pending:
            self._pending.append(robot)
        if all(r in self._pending for r in self.robots if r.serving()):
            self._flush()

    def _flush(self) -> None:
        self._batch_timer.cancel()
        pending, self._pending = self._pending, []
        if pending:
            self._infer(pending)

    def _on_timer(self) -> None:
        """Timer mode: one batch over the robots with a new observation; the others repeat their last
        command (or, with `resample`, infer again with new noise)."""
        fresh, repeat = [], []
        with self.lock:
            for robot in self.robots:
                if robot.serving() and robot.latest is not None:
                    (fresh if robot.new_observation or self.p["resample"] else repeat).append(robot)
                    robot.new_observation = False
        for robot in repeat:
            robot.repeat_last()
        if fresh:
            self._infer(fresh)

    def _infer(self, robots: list[Robot]) -> None:
        """One batched inference over `robots`' latest observations, each row with the robot's own stream."""
        runtime = self.runtime  # a reload may swap it meanwhile: this inference finishes on this one
        with self.lock:
            robots = [r for r in robots if r.serving() and r.latest is not None]
            requests = [(r.latest, r.latest_stamp, r.latest_sequence) for r in robots]
        if not robots:
            return
        start = time.perf_counter()
        try:
            out = runtime.act_streams([r.stream for r in robots], np.stack([obs for obs, _, _ in requests]))
        except Exception as exc:  # onnxruntime's own types, or anything else: the robots get the safe action
            for robot in robots:
                robot.inference_failed()
            errors = sum(r.counters["inference_errors"] for r in self.robots)
            self.get_logger().error(f"inference failed ({errors} so far), published the safe action "
                                    f"({self.p['on_timeout']}): "
                                    f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
                                    throttle_duration_sec=WARN_EVERY_S)
            return
        inference_us = (time.perf_counter() - start) * 1e6
        self.counters["batches"] += 1
        for i, (robot, (_, stamp, sequence)) in enumerate(zip(robots, requests)):
            robot.deliver(out.action[i], out.q_value[i], out.ood_score[i], inference_us, runtime, stamp, sequence)

    # ------------------------------------------------------------------ safety
    def _watchdog_loop(self, tick_s: float) -> None:
        while not self._watchdog_stop.wait(tick_s):
            try:
                now = time.monotonic()
                with self.lock:
                    if self.active:
                        for robot in self.robots:
                            robot.watchdog(now)
            except Exception as exc:  # e.g. a publisher destroyed under it at shutdown: never a traceback
                if not self._watchdog_stop.is_set():
                    self.get_logger().error(f"watchdog: {exc}", throttle_duration_sec=WARN_EVERY_S)

    def enable_robots(self, robots: list[Robot], armed: bool) -> bool:
        """Arm or disarm `robots`; False, and nothing changes, while the node is not active."""
        with self.lock:
            if not self.active:
                return False
            for robot in robots:
                robot.enable(armed)
        return True

    def _on_enable_all(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        if not self.enable_robots(self.robots, bool(request.data)):
            response.success, response.message = False, NOT_ACTIVE
            return response
        response.success = True
        response.message = f"{len(self.robots)} robots " + ("armed" if request.data else "disarmed")
        self.get_logger().info(response.message)
        return response

    def _on_reset_all(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        for robot in self.robots:
            robot.on_reset(request, Trigger.Response())
        response.success, response.message = True, f"new episode for {len(self.robots)} robots"
        return response

    def on_incompatible_qos(self, which: str):
        def log(event) -> None:
            self.counters[f"incompatible_qos_{which}"] += 1
            self.get_logger().error(f"{which} topic: a peer's QoS is incompatible (policy {event.last_policy_kind}); "
                                    f"it will not match. Set {which}_qos to match it", throttle_duration_sec=WARN_EVERY_S)
        return log

    # ------------------------------------------------------------------ reloads
    # A reload never blocks the executor: the new model is loaded, checked against itself and against
    # the serving one, and warmed up in a worker thread (onnxruntime releases the GIL meanwhile); the
    # worker then wakes the executor (a guard condition), which swaps it in between two callbacks.
    # The parameters always name what serves: a refused path is put back, a loaded one written.
    def _serving_request(self) -> tuple[str, str]:
        return self.p["model_path"], self.p["model_sha256"]

    def _requested(self, changed: dict) -> tuple[str, str]:
        path = changed.get("model_path", self.get_parameter("model_path").value)
        sha256 = changed.get("model_sha256", self.get_parameter("model_sha256").value)
        return (_typed("model_path", path, ParameterType.PARAMETER_STRING),
                _typed("model_sha256", sha256 or "", ParameterType.PARAMETER_STRING))

    def _start_load(self, path: str, sha256: str) -> str | None:
        """Start loading in the worker thread; None, or why not."""
        if self.runtime is None:
            return "not configured: configure loads the model that model_path names"
        if self._loading is not None:
            return f"a reload of {self._loading} is in progress: try again when it has answered"
        self._loading = path
        self._loader = threading.Thread(target=self._load_in_worker, args=(self.runtime, path, sha256),
                                        name="model-loader", daemon=True)
        self._loader.start()
        return None

    def _load_in_worker(self, serving: PolicyRuntime, path: str, sha256: str) -> None:
        try:
            candidate = self._load_model(path, sha256)
            reason = serving.compatible_with(candidate)
        except (ModelError, ValueError) as exc:
            candidate, reason = None, str(exc)
        except Exception as exc:  # whatever else a file can make onnxruntime raise: refused, never a crash
            candidate, reason = None, f"{type(exc).__name__}: {exc}"
        self._loaded = (path, sha256, None if reason else candidate, reason)
        self._load_done.trigger()

    def _on_model_loaded(self, refuse: str | None = None) -> None:
        """On the executor, after the worker: swap or refuse, then answer whoever waits."""
        if self._loaded is None:
            return
        (path, sha256, candidate, reason), self._loaded, self._loading = self._loaded, None, None
        waiters, self._load_waiters = self._load_waiters, []
        if refuse:
            candidate, reason = None, refuse
        if candidate is None:
            self.counters["reloads_refused"] += 1
            message = f"model {path} refused, still serving {self.p['model_path']}: {reason}"
            self.get_logger().error(message)
        else:
            with self.lock:
                self.runtime = candidate  # one reference swap: the next inference uses the new model
            self.p.update(model_path=path, model_sha256=sha256)
            self.counters["reloads"] += 1
            message = f"now serving {path} ({candidate.provenance})"
            self.get_logger().info(message)
        if self.runtime is not None and self._requested({}) != self._serving_request():
            # atomically: set one by one, the first would ask for a load of a mismatched pair
            self.set_parameters_atomically([Parameter("model_path", value=self.p["model_path"]),
                                            Parameter("model_sha256", value=self.p["model_sha256"])])
        for waiter in waiters:
            waiter.set_result((candidate is not None, message))

    def _on_set_parameters(self, params) -> SetParametersResult:
        """model_path (and model_sha256, set together to change a pinned model): accepted at once when
        typed right and no other reload is loading; the load follows (`_on_parameters_set`)."""
        changed = {p.name: p.value for p in params if p.name in RUNTIME_PARAMETERS}
        if not changed:
            return SetParametersResult(successful=True)
        try:
            request = self._requested(changed)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if self.runtime is None:  # not configured: configure loads whatever is set
            self.p.update(model_path=request[0], model_sha256=request[1])
        elif request != self._serving_request() and self._loading is not None:
            return SetParametersResult(successful=False, reason=f"a reload of {self._loading} is in progress")
        return SetParametersResult(successful=True)

    def _on_parameters_set(self, params) -> None:
        if self.runtime is None or not any(p.name in RUNTIME_PARAMETERS for p in params):
            return
        request = self._requested({})
        if request != self._serving_request():
            self._start_load(*request)

    async def _on_load_model(self, request: SetParameters.Request, response: SetParameters.Response):
        """~/load_model: model_path (and model_sha256) as in a parameter set, answered once the model
        serves, or with why it was refused (the parameter set answers before the load)."""
        names = [p.name for p in request.parameters]
        try:
            unknown = sorted(set(names) - set(RUNTIME_PARAMETERS))
            if not names or unknown:
                raise ValueError(f"load_model takes {list(RUNTIME_PARAMETERS)}, got {names}")
            error = self._start_load(*self._requested({p.name: parameter_value_to_python(p.value)
                                                        for p in request.parameters}))
        except ValueError as exc:
            error = str(exc)
        if error is None:
            waiter = Future()
            self._load_waiters.append(waiter)
            served, message = await waiter
        else:
            served, message = False, error
        response.results = [SetParametersResult(successful=served, reason=message) for _ in names or [None]]
        return response

    def _on_diagnostics(self) -> None:
        if self.runtime is None or not self._entities:
            return
        model = {"model_path": str(self.runtime.path), "mode": self.p["mode"], "out_of_bounds": self.p["out_of_bounds"],
                 **{f"model.{k}": v for k, v in self.runtime.provenance.items()}}
        statuses = []
        for robot in self.robots:
            level, message, values = robot.status()
            statuses.append(DiagnosticStatus(level=level, name=robot.label, message=message,
                                             hardware_id=self.runtime.provenance["checkpoint_sha256"][:16],
                                             values=[KeyValue(key=k, value=v) for k, v in {**values, **model}.items()]))
        header = Header(stamp=self.get_clock().now().to_msg())
        self.diagnostics_pub.publish(DiagnosticArray(header=header, status=statuses))


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPIN_PERIOD_S = 0.1  # the longest a stop request waits for the executor to look at it


def main(args=None) -> int:
    """Run the node; the process then ends here, with its exit code, without interpreter finalization:
    finalization runs the destructors of what rclpy leaves behind (DDS threads), and that is where a
    stop was seen to hang with no guard left (a node that had logged its FATAL never exited). Every
    entity was torn down explicitly by then."""
    code = _run(args)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _run(args) -> int:
    # The node handles SIGINT and SIGTERM itself: rclpy's own handler shuts the context down from
    # another thread, which races a callback that is publishing (an RCLError, or under load a stop
    # that never completes). Here a signal only asks the loop below to end; the node is then
    # destroyed and the context shut down on this thread, between callbacks. The stop handlers stay
    # to the end: a second signal during teardown must not kill the process.
    stop = threading.Event()
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: stop.set())
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # rcl's parser refuses the --ros-args (a list of mixed types, ...)
        rclpy.logging.get_logger("policy_node").fatal(f"cannot start: bad --ros-args: {str(exc).splitlines()[0]}")
        return 1
    node, code = None, 0
    try:
        if not stop.is_set():
            node, code = _serve_until(stop)
    finally:
        with exit_guard(code):
            if node is not None:
                if code == 0:  # a stop (a node that could not configure said why already)
                    node.get_logger().info("stopping")
                node.destroy_node()
            rclpy.try_shutdown()
    return code


def _serve_until(stop: threading.Event) -> tuple[PolicyNode | None, int]:
    """(the node left to destroy, the exit code): 1 when it cannot start, 0 after a stop."""
    try:
        node = PolicyNode()
    except (ModelError, ValueError) as exc:
        rclpy.logging.get_logger("policy_node").fatal(f"cannot start: {exc}")
        return None, 1
    if node.p["autostart"]:
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            return node, 1  # on_configure logged why, as FATAL: nothing more to say
        node.trigger_activate()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    while not stop.is_set():
        executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    node.stop_serving("stopped by a signal")
    node.destroy_entities()  # the watchdog thread ends before the node and the context go
    executor.shutdown(timeout_sec=SHUTDOWN_GRACE_S / 2)
    return node, 0


if __name__ == "__main__":
    raise SystemExit(main())
