"""One robot served by the policy node: its topics and services, its stream (noise and OOD pair), its
safety state (armed, stale, holding the safe action) and its counters.

A single-robot node has one Robot with no name (topics as given, services `~/enable`, `~/reset`); a
fleet node (`robots` parameter) has one per namespace: `/<name>/<observation_topic>` in,
`/<name>/<action_topic>` out, `~/<name>/enable`, `~/<name>/reset`, `~/<name>/policy_info`. Nothing
here is shared between robots but the node's lock, model and limits: a bad message from one robot
never changes another's action. Every method that touches the state named "guarded" below runs with
the node's lock held (the watchdog's thread shares it).
"""

from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64MultiArray, Header
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from dmgdp_runtime.dds import WARN_EVERY_S, keep_last_qos
from dmgdp_runtime.node_params import MAX_RATE_HZ
from dmgdp_runtime.runtime import NonFiniteObservation, ObservationError, OutOfBoundsObservation, PolicyStream
from dmgdp_runtime.scores import window_percentiles

from .observations import MalformedObservation
from .safety import safe_action
from .sources import StaleSource

SOURCE_MESSAGES = {"sensor_msgs/JointState": JointState, "nav_msgs/Odometry": Odometry, "sensor_msgs/Imu": Imu,
                   "std_msgs/Float64MultiArray": Float64MultiArray}
LATENCY_WINDOW = 1000  # inferences kept for the p50 / p99 in diagnostics
RATE_SMOOTHING = 0.1  # event mode: the command period is an average of observation intervals
class StaleStamp(MalformedObservation):
    """An input whose header stamp is too far from the node's clock."""


NOT_ACTIVE = "not active: activate the node first"  # ~/enable's answer before activation


def stamp_seconds(msg) -> float | None:
    """A stamped input's header stamp in seconds; None for an unstamped one (no header, or a zero stamp)."""
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is None or (stamp.sec == 0 and stamp.nanosec == 0):
        return None
    return stamp.sec + stamp.nanosec * 1e-9


class Robot:
    def __init__(self, node, name: str, seed: int):
        self.node, self.name, self.p = node, name, node.p
        self.stream = PolicyStream(seed)
        self.counters: Counter[str] = Counter()
        self.latency_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        # the node's own CPU time per answered observation beyond the inference's (checks, limits, the
        # publish): CPU time, so that a loaded machine's preemptions do not count as the node's work
        self.handling_us: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.inference_cpu_us = 0.0
        self.read = node.make_reader()
        self.assembler = node.make_assembler()
        self.entities: list = []
        self.armed = self.stale = self.holding = False  # guarded
        self.reset()

    # ------------------------------------------------------------------ names
    def topic(self, topic: str) -> str:
        return f"/{self.name}/{topic}" if self.name else topic

    def private(self, name: str) -> str:
        return f"~/{self.name}/{name}" if self.name else f"~/{name}"

    @property
    def label(self) -> str:
        return f"{self.node.get_fully_qualified_name()}: policy" + (f" {self.name}" if self.name else "")

    # ------------------------------------------------------------------ set-up
    def create_entities(self, observation_qos, events) -> None:
        node, p = self.node, self.p
        action_type = JointTrajectory if p.action_type == "joint_trajectory" else Float64MultiArray
        self.action_pub = node.create_publisher(
            action_type, self.topic(p.action_topic), keep_last_qos(p.action_qos, p.qos_depth, "action_qos"),
            event_callbacks=PublisherEventCallbacks(incompatible_qos=node.on_incompatible_qos("action")))
        self.info_pub = (node.create_publisher(DiagnosticArray, self.private("policy_info"), p.qos_depth)
                         if p.publish_info else None)
        observation_events = SubscriptionEventCallbacks(incompatible_qos=events)
        if self.assembler is not None:
            subscriptions = [node.create_subscription(SOURCE_MESSAGES[source.type_name], self.topic(source.topic),
                                                      lambda msg, i=i: self.on_source(i, msg), observation_qos,
                                                      event_callbacks=observation_events)
                             for i, source in enumerate(self.assembler.sources)]
        else:
            msg_type = JointState if p.observation_type == "joint_state" else Float64MultiArray
            subscriptions = [node.create_subscription(msg_type, self.topic(p.observation_topic),
                                                      self.on_observation, observation_qos,
                                                      event_callbacks=observation_events)]
        if p.goal_topic:  # before the observations: a goal and an observation that are both ready go in order
            subscriptions.insert(0, node.create_subscription(Float64MultiArray, self.topic(p.goal_topic),
                                                             self.on_goal, observation_qos,
                                                             event_callbacks=observation_events))
        self.entities = [self.action_pub, *subscriptions, *([self.info_pub] if self.info_pub else []),
                         node.create_service(SetBool, self.private("enable"), self.on_enable),
                         node.create_service(Trigger, self.private("reset"), self.on_reset)]

    def reset(self) -> None:
        """A new episode: no previous observation (the OOD pair), no last action, no pending observation."""
        self.latest = self.last_obs_time = None  # guarded
        self.nonfinite_in_row = 0
        self.last_stamp_s = self.stamp_period_s = None  # count_gaps
        self.latest_stamp, self.latest_sequence = None, 0  # the observation's header stamp, its number
        self.new_observation = False  # guarded
        self.last_action = self.last_action_time = None  # guarded
        self.last_ood: float | None = None
        self.outside_bounds = False
        self.period_s = None  # event mode: the observed input period
        self.goal, self.waiting = None, None  # goal_topic: the episode's goal, an observation that awaits it
        self.stream.reset()
        if self.assembler is not None:
            self.assembler.reset()

    # ------------------------------------------------------------------ observations
    def on_observation(self, msg) -> None:
        start, answered = time.thread_time(), self.counters["processed"]
        self.counters["received"] += 1
        if self.node.runtime is not None:
            self.serve(lambda: self.read(msg), msg)
        if self.counters["processed"] > answered:  # answered within this callback (event mode, one robot)
            self.handling_us.append((time.thread_time() - start) * 1e6 - self.inference_cpu_us)

    def on_source(self, index: int, msg) -> None:
        """One of several observation_sources: the first one triggers an observation."""
        if index == 0:
            self.counters["received"] += 1
        if self.node.runtime is None:
            return
        try:
            self.assembler.update(index, msg, time.monotonic())
        except MalformedObservation as exc:
            self.drop(exc)
            return
        if index == 0:
            self.serve(lambda: self.assembler.assemble(time.monotonic()), msg)

    def drop(self, exc: Exception) -> None:
        reason = ("dropped_stale_stamp" if isinstance(exc, StaleStamp)
                  else "dropped_out_of_bounds" if isinstance(exc, OutOfBoundsObservation)
                  else "dropped_nonfinite" if isinstance(exc, NonFiniteObservation)
                  else "dropped_stale_source" if isinstance(exc, StaleSource) else "dropped_malformed")
        self.counters[reason] += 1
        self.node.get_logger().warning(f"{self.name or 'observation'}: observation dropped "
                                       f"({self.counters[reason]} {reason} so far): {exc}",
                                       throttle_duration_sec=WARN_EVERY_S)

    def on_goal(self, msg: Float64MultiArray) -> None:
        """goal_topic: the goal the model's last observation part holds; an observation that came
        before the first goal of an episode is served as soon as the goal is known."""
        goal = np.asarray(msg.data, dtype=np.float64)
        if goal.shape != (self.node.goal_dim,) or not np.isfinite(goal).all():
            self.counters["dropped_goals"] += 1
            self.node.get_logger().warning(f"{self.name or 'goal'}: goal dropped: need {self.node.goal_dim} finite "
                                           f"values, got {goal.tolist()[:8]}", throttle_duration_sec=WARN_EVERY_S)
            return
        self.goal = goal
        waiting, self.waiting = self.waiting, None
        if waiting is not None:
            self.serve(*waiting)

    def serve(self, read, msg) -> None:
        """read() -> the observation's values; checked, recorded, and acted on in event mode."""
        runtime = self.node.runtime
        stamp_s = stamp_seconds(msg)
        self.count_gaps(stamp_s)
        try:
            self.check_age(stamp_s)
            values = read()
            if self.node.goal_dim:
                if self.goal is None:  # no goal yet in this episode: nothing to act on until one comes
                    self.counters["waiting_for_goal"] += 1
                    self.waiting = (lambda v=values: v, msg)
                    return
                values = np.concatenate([np.asarray(values, dtype=np.float64), self.goal])
            observation, inside = runtime.validate_observation(values)
        except (MalformedObservation, ObservationError) as exc:
            self.drop(exc)
            return
        self.outside_bounds = not inside
        if self.outside_bounds:  # out_of_bounds clip or allow: served, counted, flagged
            self.counters["served_out_of_bounds"] += 1
        now = time.monotonic()
        with self.node.lock:
            if self.last_obs_time is not None:
                interval = now - self.last_obs_time
                self.period_s = interval if self.period_s is None else \
                    (1 - RATE_SMOOTHING) * self.period_s + RATE_SMOOTHING * interval
            self.latest, self.last_obs_time, self.new_observation = observation, now, True
            self.latest_stamp = msg.header.stamp if hasattr(msg, "header") else None
            self.latest_sequence = self.counters["received"]
            if self.stale:
                self.stale = False
                if self.p.auto_resume:
                    self.armed = True
                self.node.get_logger().info(f"{self.name or 'observations'}: observations resumed"
                                            + ("" if self.armed else ": disarmed until ~/enable"))
        if self.p.mode == "event" and self.serving():
            self.node.request_inference(self)

    def count_gaps(self, t: float | None) -> None:
        """Observations lost before the node saw them (a KEEP_LAST queue overwritten, a sender's drop),
        estimated from the stamps of a stamped input: a gap of n periods counts n - 1. Unstamped inputs
        cannot tell; they are not counted."""
        if t is None:
            return
        last, self.last_stamp_s = self.last_stamp_s, t
        if last is None or t <= last:
            return
        dt, period = t - last, self.stamp_period_s
        if period is not None and dt > 1.5 * period:
            self.counters["lost_observations"] += int(round(dt / period)) - 1
        else:  # the input's own period, from the intervals without a gap
            self.stamp_period_s = dt if period is None else (1 - RATE_SMOOTHING) * period + RATE_SMOOTHING * dt

    def check_age(self, t: float | None) -> None:
        """A stamped input older than max_observation_age_s by the node's clock (or as far ahead) is stale;
        a zero stamp means unstamped (many drivers leave it so) and is not checked."""
        if t is None:
            return
        age_s = self.node.get_clock().now().nanoseconds * 1e-9 - t
        if abs(age_s) > self.p.max_observation_age_s:
            raise StaleStamp(f"stamp {t:.9f} is {age_s:+.3f} s from the node's clock "
                             f"(max_observation_age_s {self.p.max_observation_age_s})")

    def serving(self) -> bool:
        return self.node.active and self.armed and not self.stale

    # ------------------------------------------------------------------ actions
    def deliver(self, action: np.ndarray, q_value: float, ood_score: float, inference_us: float, runtime,
                stamp, sequence: int) -> None:
        """The model's answer to this robot's observation: limited and sent, unless it is not finite or
        the robot was disarmed while it inferred."""
        self.latency_us.append(inference_us)
        self.last_ood = float(ood_score)
        if not np.isfinite(action).all():
            self.on_nonfinite_action()
            return
        self.nonfinite_in_row = 0
        with self.node.lock:
            if not self.serving():
                return  # disarmed while it inferred (a timeout, ~/enable false, a stop): not sent
            now = time.monotonic()
            dt_s = None if self.last_action_time is None else now - self.last_action_time
            self.holding = False
            self.publish(self.node.limits.shape(action, self.last_action, dt_s), safe=False)
        self.counters["processed"] += 1
        if self.info_pub is not None:
            self.publish_info(q_value, ood_score, stamp, sequence, inference_us, runtime)

    def on_nonfinite_action(self) -> None:
        """The safe action for this observation (never the previous policy command), counted; after
        max_nonfinite_actions in a row, disarmed as on a timeout."""
        self.counters["nonfinite_actions"] += 1
        self.nonfinite_in_row += 1
        self.stream.reset()
        disarm = self.nonfinite_in_row >= self.p.max_nonfinite_actions
        with self.node.lock:
            if not self.serving():
                return
            self.publish(self.safe_action())
            if disarm:
                self.armed, self.holding = self.p.auto_resume, True
                self.stale = self.p.auto_resume  # with auto_resume, the next valid observation serves again
        who = self.name or "model"
        self.node.get_logger().warning(f"{who}: the model returned a non-finite action ({self.counters['nonfinite_actions']}"
                                       f" so far): published the safe action ({self.p.on_timeout})",
                                       throttle_duration_sec=WARN_EVERY_S)
        if disarm:
            self.node.get_logger().warning(f"{who}: {self.nonfinite_in_row} non-finite actions in a row: disarmed"
                                           + ("" if self.p.auto_resume else " until ~/enable"))

    def activate(self) -> None:
        """Lock held (on_activate): nothing received while inactive is acted on, and the watchdog starts
        afresh, as at start: it counts from the first observation after activation."""
        self.armed, self.stale, self.holding = True, False, False
        self.latest, self.new_observation, self.waiting, self.period_s = None, False, None, None
        self.last_obs_time = self.last_stamp_s = None
        self.nonfinite_in_row = 0
        self.stream.reset()

    def inference_failed(self) -> None:
        self.counters["inference_errors"] += 1
        self.stream.reset()
        with self.node.lock:
            if self.node.active:
                self.publish(self.safe_action())

    def repeat_last(self) -> None:
        """Timer mode without a new observation: the same command again, not new noise."""
        with self.node.lock:
            if self.serving() and self.last_action is not None:
                self.publish(self.last_action, safe=False)

    def command_period_s(self) -> float:
        """How often the safe action repeats: the timer's period, or the observed input period (event mode)."""
        if self.p.mode == "timer":
            return 1.0 / self.p.rate_hz
        period = self.period_s or self.p.observation_timeout_s / 5.0
        return float(np.clip(period, 1.0 / MAX_RATE_HZ, self.p.observation_timeout_s))

    def safe_action(self) -> np.ndarray:
        measured = getattr(self.read, "measured_positions", None)
        return safe_action(self.p.on_timeout, self.node.limits, self.last_action, measured)

    def publish(self, action: np.ndarray, safe: bool = True) -> None:
        """Called with the lock held."""
        action = np.asarray(action, dtype=np.float64)
        self.last_action, self.last_action_time = action, time.monotonic()
        if safe:
            self.counters["safe_actions"] += 1
        if self.p.action_type == "joint_trajectory":
            # one point, reached one command period from now (a zero header stamp: start at once); the
            # controller's cmd_timeout then stops the joints if no newer command follows
            period = Duration(nanoseconds=int(self.command_period_s() * 1e9)).to_msg()
            point = JointTrajectoryPoint(positions=action.tolist(), time_from_start=period)
            self.action_pub.publish(JointTrajectory(joint_names=self.node.action_joints, points=[point]))
        else:
            self.action_pub.publish(Float64MultiArray(data=action.tolist()))

    def publish_info(self, q_value, ood_score, stamp, sequence: int, inference_us: float, runtime) -> None:
        """~/policy_info: which observation this action answers (its stamp and number) and what came with it."""
        values = {"observation_sequence": str(sequence), "q_value": f"{float(q_value):.9g}",
                  "ood_score": f"{float(ood_score):.9g}", "inference_us": f"{inference_us:.1f}",
                  "model_sha256": runtime.sha256}
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"{self.label}: action", message="action",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        header = Header(stamp=stamp if stamp is not None else self.node.get_clock().now().to_msg())
        self.info_pub.publish(DiagnosticArray(header=header, status=[status]))

    # ------------------------------------------------------------------ safety
    def stop(self) -> None:
        """Disarm and publish the safe action once (deactivate, shutdown, a stop signal). Lock held."""
        self.armed = self.holding = False
        self.publish(self.safe_action())

    def watchdog(self, now: float) -> None:
        """Lock held: the timeout, then the safe action at the command rate."""
        if self.last_obs_time is None and not self.holding:
            return
        age_s = now - self.last_obs_time if self.last_obs_time is not None else 0.0
        if not self.stale and self.last_obs_time is not None and age_s > self.p.observation_timeout_s:
            self.stale, self.holding = True, True
            if not self.p.auto_resume:
                self.armed = False
            self.counters["timeouts"] += 1
            self.stream.reset()  # the next observation starts a new stream for the OOD pair
            self.publish(self.safe_action())
            self.node.get_logger().warning(
                f"{self.name + ': ' if self.name else ''}no valid observation for {age_s:.2f} s: repeating the safe "
                f"action ({self.p.on_timeout}) "
                + ("until observations return" if self.p.auto_resume else "until ~/enable arms the node"))
        elif self.holding and self.last_action_time is not None and \
                now - self.last_action_time >= self.command_period_s():
            self.publish(self.safe_action())

    def on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        if not self.node.enable_robots([self], bool(request.data)):
            response.success, response.message = False, NOT_ACTIVE
            return response
        response.success, response.message = True, "armed" if request.data else "disarmed: repeating the safe action"
        self.node.get_logger().info(f"{self.name + ': ' if self.name else ''}{response.message}")
        return response

    def enable(self, armed: bool) -> None:
        """Lock held (PolicyNode.enable_robots)."""
        self.armed = armed
        if not armed:
            self.holding = True
            self.publish(self.safe_action())
        else:
            self.new_observation = False  # timer mode: act on the next observation, not one from while disarmed
            if not self.stale:
                self.holding = False
        self.counters["enabled" if armed else "disabled"] += 1

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        with self.node.lock:
            self.reset()
        self.counters["resets"] += 1
        response.success, response.message = True, "new episode: previous observation and action forgotten"
        return response

    # ------------------------------------------------------------------ diagnostics
    def status(self) -> tuple[int, str, dict]:
        """(level, message, values) of this robot's diagnostics entry."""
        node, p = self.node, self.p
        level, message = DiagnosticStatus.OK, "serving"
        threshold = node.runtime.ood_threshold
        if not node.active:
            message = "inactive: not serving"
        elif self.last_obs_time is None:
            message = "waiting for observations"
        if threshold is not None and self.last_ood is not None and not self.last_ood >= threshold:  # NaN too
            level, message = DiagnosticStatus.WARN, f"out of distribution: OOD score {self.last_ood:.3g} < {threshold:.3g}"
        cusum = node.runtime.ood_cusum
        if node.runtime.persistent_ood(self.stream):  # the windowed score: low for long, if never low enough at once
            level, message = DiagnosticStatus.WARN, (f"persistently out of distribution: windowed OOD score "
                                                     f"{self.stream.cusum:.3g} > {cusum[1]:.3g}")
        if self.outside_bounds:
            level, message = DiagnosticStatus.WARN, f"observation outside the model's bounds ({p.out_of_bounds})"
        counters = self.counters + node.counters
        qos = [which for which in ("observation", "action") if counters[f"incompatible_qos_{which}"]]
        if qos:  # a peer that will never match: its data never arrives, or our actions never reach it
            level, message = DiagnosticStatus.WARN, f"incompatible QoS on the {' and '.join(qos)} topic: a peer cannot match"
        if node.active and not self.armed:
            level, message = DiagnosticStatus.WARN, "disarmed: repeating the safe action until ~/enable"
        if self.stale:
            level, message = DiagnosticStatus.WARN, f"no observation for more than {p.observation_timeout_s} s"
        latency = window_percentiles(self.latency_us, (50, 99))
        handling = window_percentiles(self.handling_us, (50,))[0]
        values = {"inference_p50_us": f"{latency[0]:.1f}", "inference_p99_us": f"{latency[1]:.1f}",
                  "handling_p50_us": f"{handling:.1f}",
                  **{k: str(counters[k]) for k in ("received", "processed", "dropped_malformed", "dropped_nonfinite",
                                                    "dropped_out_of_bounds", "served_out_of_bounds",
                                                    "dropped_stale_source", "dropped_stale_stamp", "lost_observations", "safe_actions", "nonfinite_actions",
                                                    "inference_errors", "timeouts", "reloads", "reloads_refused",
                                                    "resets", "incompatible_qos_observation",
                                                    "incompatible_qos_action", "batches",
                                                    "waiting_for_goal", "dropped_goals")},
                  "armed": str(node.active and self.armed).lower(),
                  # who listens: a controller that is not matched yet would miss the actions sent now
                  "action_subscribers": str(self.action_pub.get_subscription_count()),
                  **({"info_subscribers": str(self.info_pub.get_subscription_count())} if self.info_pub else {}),
                  "ood_score": "" if self.last_ood is None else f"{self.last_ood:.6g}",
                  "ood_threshold": "" if threshold is None else f"{threshold:.6g}",
                  "ood_windowed": "" if cusum is None else f"{self.stream.cusum:.6g}",
                  "ood_windowed_threshold": "" if cusum is None else f"{cusum[1]:.6g}"}
        if self.name:
            values["robot"] = self.name
        return level, message, values
