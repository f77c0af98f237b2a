"""policy_node: serves an exported DMGDP policy on ROS 2 topics.

    ros2 run dmgdp_ros policy_node --ros-args -p model_path:=policy.onnx        (ROS install)
    policy_node --ros-args -p model_path:=policy.onnx                           (pip install)

Observations (std_msgs/Float64MultiArray or sensor_msgs/JointState) in, actions
(std_msgs/Float64MultiArray, what ros2_control's forward_command_controller takes) out.
Nothing malformed, non-finite or stale reaches the action topic: bad observations are dropped and
counted, a non-finite action is never published, and when observations stop for longer than
`observation_timeout_s` the node publishes the safe action once and then stays silent.
Only numpy and onnxruntime do the work here (through `export.runtime`): never torch.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import threading
import time
from collections import Counter, deque

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, SetParametersResult
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header

from dmgdp_core.dds import WARN_EVERY_S, keep_last_qos
from export.runtime import OUT_OF_BOUNDS, ModelError, ObservationError, OutOfBoundsObservation, PolicyRuntime

from .observations import OBSERVATION_TYPES, JointStateReader, MalformedObservation, from_multi_array

MODES = ("event", "timer")
TIMEOUT_ACTIONS = ("zero", "hold")
MAX_RATE_HZ = 10_000.0
MAX_QOS_DEPTH = 1000
MAX_PERIOD_S = 3600.0
LATENCY_WINDOW = 1000  # inferences kept for the p50 / p99 in diagnostics

# name: (default, type, description). Only model_path and model_sha256 may change while the node runs.
PARAMETERS = {
    "model_path": ("", ParameterType.PARAMETER_STRING,
                   "exported DMGDP policy (.onnx); set at runtime to swap models (checked for compatibility)"),
    "model_sha256": ("", ParameterType.PARAMETER_STRING,
                     "when set, the model file's sha256 must equal it (start-up and reloads; the model card lists it)"),
    "observation_topic": ("observation", ParameterType.PARAMETER_STRING, "topic of the observations"),
    "action_topic": ("action", ParameterType.PARAMETER_STRING,
                     "topic of the actions (std_msgs/Float64MultiArray), e.g. /<controller>/commands"),
    "observation_type": ("float64_multi_array", ParameterType.PARAMETER_STRING,
                         "float64_multi_array, or joint_state (reordered by joint_names)"),
    "joint_names": ([], ParameterType.PARAMETER_STRING_ARRAY,
                    "joint_state only: the joints in the order the model expects"),
    "joint_state_fields": (["position", "velocity"], ParameterType.PARAMETER_STRING_ARRAY,
                           "joint_state only: which fields, concatenated in this order"),
    "mode": ("event", ParameterType.PARAMETER_STRING,
             "event: one action per observation; timer: act at rate_hz on the latest observation"),
    "rate_hz": (50.0, ParameterType.PARAMETER_DOUBLE, f"timer mode: actions per second, in (0, {MAX_RATE_HZ:g}]"),
    "qos_reliability": ("reliable", ParameterType.PARAMETER_STRING, "reliable or best_effort"),
    "qos_depth": (1, ParameterType.PARAMETER_INTEGER, f"history depth of the observation and action topics, 1..{MAX_QOS_DEPTH}"),
    "observation_timeout_s": (0.5, ParameterType.PARAMETER_DOUBLE,
                              "after this long without a valid observation, publish the safe action once"),
    "on_timeout": ("zero", ParameterType.PARAMETER_STRING,
                   "safe action: zero (clipped into the action bounds) or hold (the last action)"),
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
    (`rate_hz:=5`). Anything else is a ValueError naming the parameter."""
    if ptype == ParameterType.PARAMETER_DOUBLE and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    expected = {ParameterType.PARAMETER_STRING: str, ParameterType.PARAMETER_DOUBLE: float,
                ParameterType.PARAMETER_INTEGER: int, ParameterType.PARAMETER_STRING_ARRAY: list}[ptype]
    if ptype == ParameterType.PARAMETER_STRING_ARRAY and value is not None and not isinstance(value, str):
        value = list(value)
    if not isinstance(value, expected) or isinstance(value, bool):
        raise ValueError(f"parameter {name} must be a {expected.__name__}, got {value!r}")
    if expected is list and not all(isinstance(v, str) for v in value):
        raise ValueError(f"parameter {name} must be a list of strings, got {value!r}")
    return value


def _in_range(name: str, value, low, high, open_low: bool = False):
    """value within [low, high] ((low, high] with open_low), finite; else a ValueError naming it."""
    ok = np.isfinite(value) and (value > low if open_low else value >= low) and value <= high
    if not ok:
        raise ValueError(f"parameter {name} must be in {'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
    return value


class PolicyNode(Node):
    def __init__(self):
        super().__init__("policy_node")
        try:
            self._set_up()
        except BaseException:
            # Destroy the half-built node now, before main shuts the context down: left to the garbage
            # collector, its DDS participant outlived the context, and one such process spun at full
            # CPU instead of exiting.
            self.destroy_node()
            raise

    def _set_up(self) -> None:
        p = self._declare_parameters()
        self.mode = _choice("mode", p["mode"], MODES)
        self.on_timeout = _choice("on_timeout", p["on_timeout"], TIMEOUT_ACTIONS)
        self.out_of_bounds = _choice("out_of_bounds", p["out_of_bounds"], OUT_OF_BOUNDS)
        self.timeout_s = _in_range("observation_timeout_s", p["observation_timeout_s"], 0.0, MAX_PERIOD_S, open_low=True)
        rate_hz = _in_range("rate_hz", p["rate_hz"], 0.0, MAX_RATE_HZ, open_low=True)
        diagnostics_period_s = _in_range("diagnostics_period_s", p["diagnostics_period_s"], 0.0, MAX_PERIOD_S,
                                         open_low=True)
        qos_depth = _in_range("qos_depth", p["qos_depth"], 1, MAX_QOS_DEPTH)
        self.threads = _in_range("threads", p["threads"], 1, os.cpu_count() or 1)
        self.seed = _in_range("seed", p["seed"], 0, 2**63 - 1)
        self.candidates = _in_range("candidates", p["candidates"], 0, 1_000_000)
        if not p["model_path"]:
            raise ValueError("parameter model_path is required (an exported .onnx policy)")

        self.runtime = self._load_model(p["model_path"], p["model_sha256"])
        self._read = self._make_reader(p)
        self.counters: Counter[str] = Counter()
        self._latency_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._latest: np.ndarray | None = None
        self._last_obs_time = None
        self._stale = False
        self._last_action: np.ndarray | None = None
        self._last_ood: float | None = None
        self._outside_bounds = False

        qos = keep_last_qos(p["qos_reliability"], qos_depth)
        self.action_pub = self.create_publisher(Float64MultiArray, p["action_topic"], qos)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        msg_type = JointState if p["observation_type"] == "joint_state" else Float64MultiArray
        self.create_subscription(msg_type, p["observation_topic"], self._on_observation, qos)
        if self.mode == "timer":
            self.create_timer(1.0 / rate_hz, self._on_timer)
        self.create_timer(min(self.timeout_s / 5.0, 0.1), self._on_watchdog)
        self.create_timer(diagnostics_period_s, self._on_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"serving {self.runtime.path} ({self.runtime.provenance['algo']}, obs {self.runtime.obs_dim}, "
            f"act {self.runtime.act_dim}, K = {self.runtime.candidates}) in {self.mode} mode: "
            f"{p['observation_topic']} -> {p['action_topic']}")

    # ------------------------------------------------------------------ set-up
    def _declare_parameters(self) -> dict:
        values = {}
        for name, (default, ptype, description) in PARAMETERS.items():
            # dynamic typing: rclpy would refuse `rate_hz:=5` (an integer) with a traceback; _typed accepts
            # it as a rate and refuses what is really of the wrong type with a one-line message
            descriptor = ParameterDescriptor(type=ptype, description=description, dynamic_typing=True,
                                             read_only=name not in RUNTIME_PARAMETERS)
            value = self.declare_parameter(name, default, descriptor).value
            values[name] = default if value is None else _typed(name, value, ptype)
        return values

    def _load_model(self, path: str, sha256: str = "") -> PolicyRuntime:
        # The runtime checks the file against itself (metadata vs graph, a trial inference) and its sha256.
        runtime = PolicyRuntime(path, seed=self.seed, threads=self.threads, expect_sha256=sha256 or None,
                                out_of_bounds=self.out_of_bounds)
        if self.candidates not in (0, runtime.candidates):
            raise ModelError(f"model {path} samples K = {runtime.candidates} candidates per action, "
                             f"the candidates parameter asks for {self.candidates}")
        return runtime

    def _make_reader(self, p: dict):
        kind = _choice("observation_type", p["observation_type"], OBSERVATION_TYPES)
        if kind == "float64_multi_array":
            return from_multi_array
        reader = JointStateReader(list(p["joint_names"]), list(p["joint_state_fields"]))
        if reader.size != self.runtime.obs_dim:
            raise ValueError(f"{len(reader.joint_names)} joints x {len(reader.fields)} fields = {reader.size} "
                             f"values, the model observes {self.runtime.obs_dim}")
        return reader

    # ------------------------------------------------------------------ callbacks
    def _on_observation(self, msg) -> None:
        self.counters["received"] += 1
        try:
            values = self._read(msg)
            observation = self.runtime.validate_observation(values)
        except (MalformedObservation, ObservationError) as exc:
            reason = ("dropped_out_of_bounds" if isinstance(exc, OutOfBoundsObservation)
                      else "dropped_nonfinite" if "NaN" in str(exc) else "dropped_malformed")
            self.counters[reason] += 1
            self.get_logger().warning(f"observation dropped ({self.counters[reason]} {reason} so far): {exc}",
                                      throttle_duration_sec=WARN_EVERY_S)
            return
        self._outside_bounds = not self.runtime.in_bounds(np.atleast_2d(observation))[0]
        if self._outside_bounds:  # out_of_bounds clip or allow: served, counted, flagged
            self.counters["served_out_of_bounds"] += 1
        self._latest, self._last_obs_time = observation, self.get_clock().now()
        if self._stale:
            self._stale = False
            self.get_logger().info("observations resumed")
        if self.mode == "event":
            self._act(observation)

    def _on_timer(self) -> None:
        if self._latest is not None and not self._stale:
            self._act(self._latest)

    def _on_watchdog(self) -> None:
        if self._stale or self._last_obs_time is None:
            return
        age_s = (self.get_clock().now() - self._last_obs_time).nanoseconds * 1e-9
        if age_s > self.timeout_s:
            self._stale = True
            self.counters["timeouts"] += 1
            self.runtime.reset()  # the next observation starts a new stream for the OOD pair
            self._publish(self._safe_action())
            self.get_logger().warning(f"no valid observation for {age_s:.2f} s: published the safe action "
                                      f"({self.on_timeout}) once; silent until observations return")

    def _on_set_parameters(self, params) -> SetParametersResult:
        """A new model_path (and model_sha256, set together to change a pinned model) is loaded, checked
        against itself and against the serving model, and swapped in only if all of that holds."""
        changed = {p.name: p.value for p in params if p.name in RUNTIME_PARAMETERS}
        if not changed:
            return SetParametersResult(successful=True)
        path = changed.get("model_path", str(self.runtime.path))
        sha256 = changed.get("model_sha256", self.get_parameter("model_sha256").value)
        try:
            path, sha256 = _typed("model_path", path, ParameterType.PARAMETER_STRING), \
                _typed("model_sha256", sha256 or "", ParameterType.PARAMETER_STRING)
            candidate = self._load_model(path, sha256)
            reason = self.runtime.compatible_with(candidate)
        except (ModelError, ValueError) as exc:
            reason = str(exc)
        if reason:
            self.counters["reloads_refused"] += 1
            self.get_logger().error(f"model {path} refused, still serving {self.runtime.path}: {reason}")
            return SetParametersResult(successful=False, reason=reason)
        self.runtime = candidate  # one reference swap: the next callback uses the new model
        self.counters["reloads"] += 1
        self.get_logger().info(f"now serving {candidate.path} ({candidate.provenance})")
        return SetParametersResult(successful=True)

    def _on_diagnostics(self) -> None:
        level, message = DiagnosticStatus.OK, "serving"
        if self._last_obs_time is None:
            message = "waiting for observations"
        threshold = self.runtime.ood_threshold
        if threshold is not None and self._last_ood is not None and not self._last_ood >= threshold:  # NaN too
            level, message = DiagnosticStatus.WARN, f"out of distribution: D = {self._last_ood:.3g} < {threshold:.3g}"
        if self._outside_bounds:
            level, message = DiagnosticStatus.WARN, f"observation outside the model's bounds ({self.out_of_bounds})"
        if self._stale:
            level, message = DiagnosticStatus.WARN, f"no observation for more than {self.timeout_s} s"
        latency = np.percentile(self._latency_us, [50, 99]) if self._latency_us else (float("nan"),) * 2
        values = {"inference_p50_us": f"{latency[0]:.1f}", "inference_p99_us": f"{latency[1]:.1f}",
                  **{k: str(self.counters[k]) for k in ("received", "processed", "dropped_malformed",
                                                        "dropped_nonfinite", "dropped_out_of_bounds",
                                                        "served_out_of_bounds",
                                                        "nonfinite_actions", "inference_errors", "timeouts",
                                                        "reloads", "reloads_refused")},
                  "ood_score": "" if self._last_ood is None else f"{self._last_ood:.6g}",
                  "ood_threshold": "" if threshold is None else f"{threshold:.6g}",
                  "model_path": str(self.runtime.path), "mode": self.mode, "out_of_bounds": self.out_of_bounds,
                  **{f"model.{k}": v for k, v in self.runtime.provenance.items()}}
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: policy", message=message,
                                  hardware_id=self.runtime.provenance["checkpoint_sha256"][:16],
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        header = Header(stamp=self.get_clock().now().to_msg())
        self.diagnostics_pub.publish(DiagnosticArray(header=header, status=[status]))

    # ------------------------------------------------------------------ acting
    def _act(self, observation: np.ndarray) -> None:
        start = time.perf_counter()
        try:
            out = self.runtime.act(observation)
        except Exception as exc:  # onnxruntime's own types, or anything else: the robot gets the safe action
            self.counters["inference_errors"] += 1
            self.runtime.reset()
            self._publish(self._safe_action())
            self.get_logger().error(f"inference failed ({self.counters['inference_errors']} so far), published the "
                                    f"safe action ({self.on_timeout}): {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}",
                                    throttle_duration_sec=WARN_EVERY_S)
            return
        self._latency_us.append((time.perf_counter() - start) * 1e6)
        self._last_ood = float(out.ood_score)
        if not np.isfinite(out.action).all():
            self.counters["nonfinite_actions"] += 1
            self.get_logger().error("the model returned a non-finite action: not published",
                                    throttle_duration_sec=WARN_EVERY_S)
            return
        self._publish(out.action)
        self.counters["processed"] += 1

    def _safe_action(self) -> np.ndarray:
        if self.on_timeout == "hold" and self._last_action is not None:
            return self._last_action
        return np.clip(np.zeros(self.runtime.act_dim), self.runtime.action_low, self.runtime.action_high)

    def _publish(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64)
        self._last_action = action
        self.action_pub.publish(Float64MultiArray(data=action.tolist()))


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPIN_PERIOD_S = 0.1  # the longest a stop request waits for the executor to look at it
SHUTDOWN_GRACE_S = 5.0  # after a stop, the process exits within this even if DDS teardown hangs


def main(args=None) -> int:
    # The node handles SIGINT and SIGTERM itself: rclpy's own handler shuts the context down from
    # another thread, which races a callback that is publishing (an RCLError, or under load a stop
    # that never completes). Here a signal only asks the loop below to end; the node is then
    # destroyed and the context shut down on this thread, between callbacks.
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in STOP_SIGNALS}
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        if stop.is_set():
            return 0
        try:
            node = PolicyNode()
        except (ModelError, ValueError) as exc:
            rclpy.logging.get_logger("policy_node").fatal(f"cannot start: {exc}")
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set():
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    finally:
        # DDS teardown has been seen to hang (README, "Known issue"): a stop must still end the process.
        # The timer exits 0 after the grace period; should the hang hold the GIL, so that no Python
        # thread runs, faulthandler's native watchdog writes every thread's stack to stderr and exits 1.
        guard = threading.Timer(SHUTDOWN_GRACE_S, os._exit, args=(0,))
        guard.daemon = True
        guard.start()
        faulthandler.dump_traceback_later(2 * SHUTDOWN_GRACE_S, exit=True)
        if node is not None:
            node.get_logger().info("stopping")
            node.destroy_node()
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
        guard.cancel()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
