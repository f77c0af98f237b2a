"""The served OOD score: the discriminator's pair score and two distances, each as a tail probability.

The discriminator D scores a (previous state, previous action, state, action) pair. Trained to tell the
data's pairs from the policy's own, it has no reason to score a state the data never visits as
unlikely: on random-action roll-outs of HalfCheetah it ranked such states *above* the policy's own
(AUROC 0.20, reports/dmgdp-vs-dql/notes.md). So the served score also asks whether the state, and
the step from the previous observation to it, lie where the data's do, and puts every answer on one
scale, the share of training pairs (fed as served: the policy's action in the last slot) that look
less like the data:

    z(x)      = (x - mu) / sigma                    per-dimension standardisation (of states, of steps)
    m(x)      = min_j ||z(x) - c_j||^2              squared distance to the nearest of M centres c_j
                                                    (k-means of the data; the tail is fitted on other states)
    t_m(x)    = min(1, 0.5 exp(-(m(x) - m50) / b)),  b = (m99 - m50) / ln 50
    t_D(pair) = min(1, 0.5 exp((D - D50) / b_D)),     b_D = (D50 - D01) / ln 50
    ood_score = min(t_D(pair), t_m(s), t_m(s - s_prev))     (no t_D for a model without D)

Each t is an exponential tail through the data's median (0.5) and its 1 % point (0.01), so any term
alone can flag a case: a pair D finds unlike the data's, a state the data never visited (noise, a
robot pushed elsewhere), a step the data never took (a shuffled, dropped or glitched stream). A
nearest-neighbour distance rather than one ellipsoid, because a gait's states lie on a cycle and an
ellipsoid around it holds states the data never had (README, "Export"). The threshold
(`dmgdp.ood_threshold`) is the 1 % quantile of the final score over training pairs as served. On a
stream's first step the runtime pairs the observation with itself: its step term is not meaningful.

A per-step threshold misses a persistent shift that lowers every score a little (a sensor offset).
Beside it each stream serves a windowed score, a CUSUM of -log(score) (`dmgdp_runtime/windowed.py`), whose
drift and threshold (`dmgdp.ood_cusum`) are set here on stretches of the data's own episodes.

The terms are a graph transform fitted on the raw observations, so they apply to a fresh export and
to a model exported without them (`dmgdp calibrate-ood`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper

from dmgdp_runtime import contract as C
from dmgdp_runtime.runtime import action_scale
from dmgdp_runtime.windowed import cusum_constants

NODE_PREFIX = "ood_calibration_"  # the transform's nodes: `dmgdp quantize` keeps them fp32
PAIR_SCORE = "ood_calibration_pair_score"  # the graph's former ood_score (D, or 1), before the transform
CUSUM_STRETCHES, CUSUM_STRETCH_STEPS = 8, 1000  # the data's episodes the windowed score is set on
CENTRES = 256  # M: the distance reads M x obs_dim weights per call (the served cost: docs/export-and-ood.md)
FIT_ROWS = 65536  # the states the centres are fitted on
KMEANS_ITERATIONS = 20
CALIBRATION_ROWS = 4096
TAIL_AT_Q01 = 0.01


@dataclass(frozen=True)
class Tail:
    """t(x) = min(1, 0.5 exp(sign (x - median) / b)): 0.5 at the data's median, 0.01 at its 1 % point
    (`sign` = +1 where low values are rare, as for D; -1 where high ones are, as for a distance)."""
    median: float
    scale: float  # b
    sign: float

    @classmethod
    def through(cls, median: float, one_percent: float, sign: float) -> Tail | None:
        """The tail through the median and the 1 % point; None where the two coincide (a constant score)."""
        spread = sign * (median - one_percent)
        return cls(median, spread / math.log(0.5 / TAIL_AT_Q01), sign) if spread > 1e-9 else None

    def log_affine(self) -> tuple[float, float]:
        """(rate, offset) with log t(x) = min(0, rate x + offset): the form the graph computes."""
        rate = self.sign / self.scale
        return rate, math.log(0.5) - rate * self.median

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.minimum(1.0, 0.5 * np.exp(self.sign * (np.asarray(x, np.float64) - self.median) / self.scale))


def kmeans(x: np.ndarray, k: int, seed: int = 0, iterations: int = KMEANS_ITERATIONS) -> np.ndarray:
    """k centres of the rows of x: k-means++ seeding, then Lloyd's iterations (an empty cluster keeps
    its centre). Centres that summarise the data let a few hundred stand in for thousands of samples."""
    rng = np.random.default_rng(seed)
    centres = [x[rng.integers(len(x))]]
    nearest = ((x - centres[0]) ** 2).sum(axis=1)
    for _ in range(1, k):
        total = nearest.sum()
        pick = rng.choice(len(x), p=nearest / total) if total > 0 else rng.integers(len(x))
        centres.append(x[pick])
        nearest = np.minimum(nearest, ((x - x[pick]) ** 2).sum(axis=1))
    c = np.array(centres)
    for _ in range(iterations):
        label = (-2 * x @ c.T + (c ** 2).sum(axis=1)).argmin(axis=1)
        counts = np.bincount(label, minlength=k)
        sums = np.zeros_like(c)
        np.add.at(sums, label, x)
        filled = counts > 0
        c[filled] = sums[filled] / counts[filled, None]
    return c


@dataclass(frozen=True)
class StateDistance:
    """m(s): squared standardised distance to the nearest of M centres (k-means of training states)."""
    mean: np.ndarray  # [obs_dim]
    std: np.ndarray  # [obs_dim]
    centres: np.ndarray  # [M, obs_dim], standardised

    @classmethod
    def fit(cls, observations: np.ndarray, seed: int = 0) -> tuple[StateDistance, np.ndarray]:
        """The distance, with CENTRES k-means centres of a random half of the states (at most
        FIT_ROWS), and its values on as many other training states as calibrate it (CALIBRATION_ROWS)."""
        x = np.asarray(observations, np.float64)
        mean = x.mean(axis=0)
        std = np.maximum(x.std(axis=0), 1e-6)  # a constant dimension (a fixed goal) stays strict, not infinite
        order = np.random.default_rng(seed).permutation(len(x))
        fit_rows = min(FIT_ROWS, len(x) // 2)
        held_out = order[fit_rows:fit_rows + CALIBRATION_ROWS]
        distance = cls(mean, std, kmeans((x[order[:fit_rows]] - mean) / std, min(CENTRES, fit_rows), seed))
        return distance, distance(x[held_out])

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        z = (np.atleast_2d(np.asarray(observations, np.float64)) - self.mean) / self.std
        return np.maximum(((z ** 2).sum(axis=1, keepdims=True) - 2 * z @ self.centres.T
                           + (self.centres ** 2).sum(axis=1)).min(axis=1), 0.0)


# the views of a step whose distance to the data's is a term: the state itself, and its change since
# the previous observation (a shuffled, dropped or glitched stream changes by more than the data ever did)
VIEWS = {"state": lambda obs, prev: obs, "step": lambda obs, prev: obs - prev}


@dataclass(frozen=True)
class DistanceTerm:
    view: str  # a key of VIEWS
    distance: StateDistance
    tail: Tail

    @classmethod
    def fit(cls, view: str, samples: np.ndarray) -> DistanceTerm:
        distance, held_out = StateDistance.fit(samples)
        median = float(np.median(held_out))
        tail = Tail.through(median, float(np.quantile(held_out, 0.99)), sign=-1.0)
        return cls(view, distance, tail or Tail(median, 1e-6, -1.0))  # all samples alike: only they pass

    def __call__(self, observations: np.ndarray, prev_observations: np.ndarray) -> np.ndarray:
        return self.tail(self.distance(VIEWS[self.view](np.asarray(observations, np.float64),
                                                        np.asarray(prev_observations, np.float64))))


@dataclass(frozen=True)
class OodCalibration:
    terms: tuple[DistanceTerm, ...]
    pair_tail: Tail | None  # None: the pair score is constant (no D)

    def score(self, pair_scores: np.ndarray, observations: np.ndarray, prev_observations: np.ndarray) -> np.ndarray:
        """The served ood_score from the former one (D) and the observations, in numpy."""
        tails = [term(observations, prev_observations) for term in self.terms]
        if self.pair_tail is not None:
            tails.append(self.pair_tail(pair_scores))
        return np.minimum.reduce(tails)

    def describe(self) -> str:
        """The metadata value (JSON): how the score was made; the centres live in the graph."""
        tail = lambda t: None if t is None else {"median": t.median, "scale": t.scale}  # noqa: E731
        return json.dumps({"centres": len(self.terms[0].distance.centres), "centres_from": "k-means",
                           "tail_at_q01": TAIL_AT_Q01,
                           "pair_score": tail(self.pair_tail), **{f"{t.view}_distance": tail(t.tail) for t in self.terms}})


def fit_calibration(model_bytes: bytes, meta: dict[str, str], transitions) -> OodCalibration:
    """Fit the tails on the training data: the distances' on held-out states and steps, D's on training
    pairs as served."""
    steps = transitions.next_observations[transitions.has_next] - transitions.observations[transitions.has_next]
    terms = (DistanceTerm.fit("state", transitions.observations), DistanceTerm.fit("step", steps))
    pairs = served_scores(model_bytes, meta, transitions)
    return OodCalibration(terms, Tail.through(float(np.median(pairs)), float(np.quantile(pairs, 0.01)), sign=1.0))


def add_calibration(graph: onnx.GraphProto, calibration: OodCalibration) -> None:
    """Rewire the graph so that ood_score is the smallest of the calibration's tails."""
    if any(n.name.startswith(NODE_PREFIX) for n in graph.node):
        raise ValueError("the graph's OOD score is already calibrated")
    producer = next(n for n in graph.node if C.OOD_SCORE in n.output)
    producer.output[list(producer.output).index(C.OOD_SCORE)] = PAIR_SCORE

    def const(name: str, value) -> str:
        value = np.asarray(value)
        value = value if value.dtype == np.int64 else value.astype(np.float32)
        graph.initializer.append(numpy_helper.from_array(value, NODE_PREFIX + name))
        return NODE_PREFIX + name

    def node(op: str, *inputs: str, out: str | None = None, **attrs) -> str:
        out = out or f"{NODE_PREFIX}{op.lower()}_{len(graph.node)}"
        graph.node.append(helper.make_node(op, list(inputs), [out], name=NODE_PREFIX + out.removeprefix(NODE_PREFIX),
                                           **attrs))
        return out

    axis = const("axis", np.array([1], np.int64))

    def log_tail(x: str, t: Tail, name: str) -> str:  # rate x + offset: log t(x) before the cap at 0
        rate, offset = t.log_affine()
        return node("Add", node("Mul", x, const(f"{name}_rate", rate)), const(f"{name}_offset", offset))

    def log_distance_tail(v: str, d: StateDistance, t: Tail, name: str) -> str:
        """[B]: log t(min_j ||z - c_j||^2) before the cap, z = (v - mean) / std. The tail's rate is negative,
        so rate * min_j (...) = max_j (rate * ...), and ||z||^2 is the same for every j:
        rate ||z||^2 + max_j (rate (||c_j||^2 - 2 z.c_j)) + offset, with the rate and the 1 / std folded
        into two constant products."""
        rate, offset = t.log_affine()
        centred = node("Sub", v, const(f"{name}_mean", d.mean))
        z_sq = node("ReduceSumSquare", node("Mul", centred, const(f"{name}_root_rate_inv_std", np.sqrt(-rate) / d.std)),
                    axis, keepdims=0)  # -rate ||z||^2
        scores = node("Gemm", centred, const(f"{name}_centres", -2.0 * rate * d.centres.T / d.std[:, None]),
                      const(f"{name}_centres_bias", rate * (d.centres ** 2).sum(axis=1) + offset))
        return node("Sub", node("ReduceMax", scores, axis, keepdims=0), z_sq)

    views = {"state": lambda: C.OBSERVATION, "step": lambda: node("Sub", C.OBSERVATION, C.PREV_OBSERVATION)}
    logs = [log_distance_tail(views[term.view](), term.distance, term.tail, term.view) for term in calibration.terms]
    if calibration.pair_tail is not None:
        logs.append(log_tail(PAIR_SCORE, calibration.pair_tail, "pair"))
    # min over the terms of min(1, t) = exp(min(0, min of the logs)): one Exp for every term
    node("Exp", node("Min", *logs, const("zero", 0.0)), out=C.OOD_SCORE)


def _feed(meta: dict[str, str], transitions, rows: np.ndarray, rng: np.random.Generator) -> dict:
    """Graph inputs for the data's transitions `rows`: each row the state after it, paired with the
    state and the action before it as the runtime pairs a stream's, and fresh noise."""
    act_dim, k, n = int(meta[C.META_ACT_DIM]), int(meta[C.META_CANDIDATES]), int(meta[C.META_N_TIMESTEPS])
    center, half = action_scale(json.loads(meta[C.META_ACTION_LOW]), json.loads(meta[C.META_ACTION_HIGH]))
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
    return {C.OBSERVATION: f32(transitions.next_observations[rows]),
            C.NOISE: f32(rng.standard_normal((len(rows), k, n + 1, act_dim))),
            C.PREV_OBSERVATION: f32(transitions.observations[rows]),
            C.PREV_ACTION: f32(center + half * transitions.actions[rows])}


def served_feeds(meta: dict[str, str], transitions, batches: int, rows: int, seed: int) -> list[dict]:
    """Graph inputs from the training data: each row a data state with the pair before it, and fresh noise,
    as the runtime feeds a stream. At most as many rows as the data has pairs."""
    rng = np.random.default_rng(seed)
    pairs = np.flatnonzero(transitions.has_next)
    if len(pairs) == 0:
        raise ValueError("the training data has no (state, next state) pair to feed")
    batches = min(batches, len(pairs))
    rows = min(rows, len(pairs) // batches)
    idx = rng.choice(pairs, batches * rows, replace=False).reshape(batches, rows)
    return [_feed(meta, transitions, i, rng) for i in idx]


def _session(model_bytes: bytes) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model_bytes, options, providers=["CPUExecutionProvider"])


def served_scores(model_bytes: bytes, meta: dict[str, str], transitions, seed: int = 0) -> np.ndarray:
    """The model's ood_score over CALIBRATION_ROWS training pairs fed as the runtime feeds them."""
    session = _session(model_bytes)
    feeds = served_feeds(meta, transitions, batches=CALIBRATION_ROWS // 256, rows=256, seed=seed)
    return np.concatenate([session.run([C.OOD_SCORE], f)[0] for f in feeds])


def sequential_scores(model_bytes: bytes, meta: dict[str, str], transitions, stretches: int = CUSUM_STRETCHES,
                      length: int = CUSUM_STRETCH_STEPS, seed: int = 2) -> list[np.ndarray]:
    """The served score along `stretches` stretches of the data's episodes, step after step, each row
    paired with the step before it as a stream pairs it: what the windowed score sees."""
    session = _session(model_bytes)
    rng = np.random.default_rng(seed)
    ends = np.flatnonzero(~transitions.has_next)  # each episode's last transition
    starts = np.concatenate([[0], ends[:-1] + 1])
    out = []
    for start in rng.choice(starts, min(stretches, len(starts)), replace=False):
        stop = min(ends[ends >= start][0], start + length)  # the last row of a stretch has no next pair
        if stop > start:
            out.append(session.run([C.OOD_SCORE], _feed(meta, transitions, np.arange(start, stop), rng))[0])
    return out


def calibrate(proto: onnx.ModelProto, meta: dict[str, str], transitions) -> dict[str, str]:
    """Calibrate a model's OOD score in place (graph) and return the metadata that says how: the fitted
    tails, the final score's quantiles as served with the default alarm threshold, its 1 % point, and
    the windowed score's constants."""
    calibration = fit_calibration(proto.SerializeToString(), meta, transitions)
    add_calibration(proto.graph, calibration)
    model_bytes = proto.SerializeToString()
    final = served_scores(model_bytes, meta, transitions, seed=1)
    quantiles = {f"q{p:02d}": float(np.quantile(final, p / 100)) for p in (1, 5, 50)}
    cusum = cusum_constants(final, sequential_scores(model_bytes, meta, transitions))
    return {C.META_OOD_CALIBRATION: calibration.describe(), C.META_OOD_QUANTILES: json.dumps(quantiles),
            C.META_OOD_THRESHOLD: str(quantiles["q01"]), C.META_OOD_CUSUM: json.dumps(cusum)}
