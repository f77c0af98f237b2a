"""A policy graph served at batch 1 by a C loop (native/graph.c) instead of onnxruntime.

At batch 1 a one-step model's graph is some sixty nodes over vectors of at most 400 floats: the
arithmetic takes a few microseconds, onnxruntime's dispatch of each node and the numpy around one call
take the rest. The planner reads the model's own ONNX file (onnx_wire), works out each tensor's shape
at batch 1, and lowers every node to a loop over one float arena; a graph with an operator or a
broadcast it does not lower is left to onnxruntime, and so is every batch of more than one row. The
runtime compares the plan's outputs with onnxruntime's on its trial inputs before it serves with it
(PolicyRuntime, `backend`).
"""

from __future__ import annotations

import ctypes
import threading
from pathlib import Path

import numpy as np

from . import contract as C
from .native import HERE, NativeUnavailable, compiled
from .onnx_wire import Graph, Node, read_graph

SOURCE = HERE / "graph.c"
FLAGS = ["-O3", "-march=native", "-fPIC", "-shared"]

# graph.c's operation codes and record layout
BINARY = {"Add": 1, "Sub": 2, "Mul": 3, "Div": 4, "Min": 5, "Max": 6}
UNARY = {"Exp": 10, "Sigmoid": 11, "Tanh": 12, "Relu": 13, "LeakyRelu": 14, "Softplus": 15, "Neg": 18, "Sqrt": 19}
OP_CLIP, OP_COPY, OP_GEMV, OP_GEMV16 = 16, 17, 30, 31
REDUCE = {"ReduceSum": 40, "ReduceSumSquare": 41, "ReduceMax": 42, "ReduceMin": 43}
ALIASES = ("Identity", "Reshape", "Squeeze", "Unsqueeze", "Flatten")
OP_INTS, OP_FLOATS = 9, 2
FLOAT = 1  # TensorProto.FLOAT
IO_FIELDS = ("obs", "noise", "prev_obs", "prev_act", "action", "q", "ood", "obs_low", "obs_high",
             "act_low", "act_high", "act_mid", "obs_dim", "act_dim", "has_bounds")
OUT_OF_BOUNDS_MODES = {"reject": 0, "clip": 1, "allow": 2}
NON_FINITE, OUT_OF_BOUNDS, NON_FINITE_ACTION, OUTSIDE = 1, 2, 3, 4  # graph.c's return codes


def blocked(w: np.ndarray) -> np.ndarray:
    """W [n, m] in graph.c's gemv order: its runs of 64 columns, then one of the whole eights left, then
    the rest, each run stored row after row (flat, in w's own float type)."""
    n, m = w.shape
    edges = list(range(0, m - m % 64 + 1, 64)) + [m - m % 8, m]
    runs = [w[:, a:b] for a, b in zip(edges[:-1], edges[1:]) if b > a]
    return np.concatenate([np.ascontiguousarray(r).ravel() for r in runs])


def packed_halves(w16: np.ndarray) -> np.ndarray:
    """fp16 weights in gemv order as the float32 words of the arena that hold them, two to a word (their
    bits, never their values: graph.c reads them back as halves)."""
    flat = blocked(w16).astype(np.float16)
    if flat.size % 2:
        flat = np.append(flat, np.float16(0))
    return flat.view(np.float32)


class Unsupported(ValueError):
    """A graph (or a node of it) that the native plan does not lower: onnxruntime serves it."""


def _library() -> ctypes.CDLL:
    try:  # libmvec's vector exp where glibc has it (x86-64); plain expf otherwise
        lib = compiled(SOURCE, [*FLAGS, "-DDMGDP_LIBMVEC"], libs=("-lmvec", "-lm"))
    except NativeUnavailable:
        lib = compiled(SOURCE, FLAGS)
    lib.check_row.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
    lib.check_row.restype = ctypes.c_int
    lib.serve_row.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int, ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    lib.serve_row.restype = ctypes.c_int
    lib.run_plan.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_int]
    lib.run_plan.restype = None
    return lib


class _Planner:
    """Tensors at batch 1: each graph value gets (offset into the arena, shape)."""

    def __init__(self, graph: Graph, input_shapes: dict[str, tuple[int, ...]]):
        self.chunks: list[np.ndarray] = []
        self.size = 0
        self.values: dict[str, tuple[int, tuple[int, ...]]] = {}
        self.constants: dict[str, np.ndarray] = {}
        self.halves: dict[str, np.ndarray] = {}  # float constants cast up from fp16: a product reads them as stored
        self.ops: list[tuple[list[int], list[float]]] = []
        for name, shape in input_shapes.items():
            self.values[name] = (self._alloc(int(np.prod(shape))), shape)
        for name, array in graph.initializers.items():
            self.constants[name] = array

    def _alloc(self, n: int, data: np.ndarray | None = None) -> int:
        offset = self.size
        self.chunks.append(np.zeros(n, np.float32) if data is None else np.asarray(data, np.float32).ravel())
        self.size += n
        return offset

    def value(self, name: str) -> tuple[int, tuple[int, ...]]:
        """A float value's (offset, shape); a constant is placed in the arena on first use."""
        if name not in self.values:
            if name not in self.constants:
                raise Unsupported(f"value {name!r} is neither a graph input, an initializer nor computed")
            array = self.constants[name]
            if array.dtype.kind != "f":
                raise Unsupported(f"{name!r} is a {array.dtype} tensor used as data")
            self.values[name] = (self._alloc(array.size, array), tuple(array.shape))
        return self.values[name]

    def constant(self, name: str, what: str) -> np.ndarray:
        if name not in self.constants:
            raise Unsupported(f"{what} {name!r} is not a constant")
        return self.constants[name]

    def emit(self, code: int, out: int, a: int = 0, b: int = 0, c: int = -1, n: int = 0, m: int = 0,
             sa: int = 1, sb: int = 1, alpha: float = 0.0, beta: float = 0.0) -> None:
        self.ops.append(([code, out, a, b, c, n, m, sa, sb], [alpha, beta]))

    def new(self, name: str, shape: tuple[int, ...]) -> int:
        offset = self._alloc(max(int(np.prod(shape)), 1))
        self.values[name] = (offset, shape)
        return offset

    # ------------------------------------------------------------------ nodes
    def lower(self, node: Node) -> None:
        if node.domain not in ("", "ai.onnx"):
            raise Unsupported(f"operator {node.domain}.{node.op_type}")
        op = node.op_type
        if op == "Constant":
            value = node.attributes.get("value")
            if not isinstance(value, np.ndarray):
                raise Unsupported("a Constant without a tensor value")
            self.constants[node.outputs[0]] = value
        elif op in BINARY:
            self._elementwise(node, BINARY[op])
        elif op in UNARY:
            offset, shape = self.value(node.inputs[0])
            out = self.new(node.outputs[0], shape)
            alpha = float(node.attributes.get("alpha", 0.01)) if op == "LeakyRelu" else 0.0
            self.emit(UNARY[op], out, offset, n=int(np.prod(shape)), alpha=alpha)
        elif op == "Clip":
            offset, shape = self.value(node.inputs[0])
            names = [*node.inputs[1:3], "", ""]
            low, high = (float(self.constant(name, "Clip's bound").reshape(-1)[0]) if name
                         else float(node.attributes.get(key, default))
                         for name, key, default in ((names[0], "min", -np.inf), (names[1], "max", np.inf)))
            out = self.new(node.outputs[0], shape)
            self.emit(OP_CLIP, out, offset, n=int(np.prod(shape)), alpha=low, beta=high)
        elif op in ALIASES:
            offset, shape = self.value(node.inputs[0])
            self.values[node.outputs[0]] = (offset, self._alias_shape(node, shape))
        elif op == "Concat":
            self._concat(node)
        elif op == "Split":
            self._split(node)
        elif op == "Cast":
            self._cast(node)
        elif op in ("Gemm", "MatMul"):
            self._gemv(node)
        elif op in REDUCE:
            self._reduce(node, REDUCE[op])
        else:
            raise Unsupported(f"operator {op}")

    def _elementwise(self, node: Node, code: int) -> None:
        operands = [self.value(name) for name in node.inputs]
        shape = tuple(np.broadcast_shapes(*(s for _, s in operands)))
        size = int(np.prod(shape))
        stripped = tuple(d for d in shape if d != 1)
        strides = []
        for name, (_, s) in zip(node.inputs, operands):
            n = int(np.prod(s))
            if n == 1:
                strides.append(0)
            elif n == size and tuple(d for d in s if d != 1) == stripped:
                strides.append(1)
            else:
                raise Unsupported(f"{node.op_type} broadcasts {name!r} of shape {list(s)} to {list(shape)}")
        out = self.new(node.outputs[0], shape)
        (first, _), sa = operands[0], strides[0]
        if len(operands) == 1:  # a one-input Min / Max is a copy
            self.emit(OP_COPY, out, first, n=size)
            return
        for (offset, _), sb in zip(operands[1:], strides[1:]):
            self.emit(code, out, first, offset, n=size, sa=sa, sb=sb)
            first, sa = out, 1

    def _cast(self, node: Node) -> None:
        """Cast to float: of a constant, folded here (fp16 weights, `dmgdp quantize --precision fp16`, stay
        fp16 for the products that read them); of a computed value, nothing (the arena holds floats)."""
        if int(node.attributes.get("to", 0)) != FLOAT:
            raise Unsupported(f"Cast to data type {node.attributes.get('to')}")
        name, out = node.inputs[0], node.outputs[0]
        if name in self.values or name not in self.constants:
            self.values[out] = self.value(name)
            return
        array = self.constants[name]
        self.constants[out] = array.astype(np.float32)
        if array.dtype == np.float16:
            self.halves[out] = array

    def _alias_shape(self, node: Node, shape: tuple[int, ...]) -> tuple[int, ...]:
        op, size = node.op_type, int(np.prod(shape))
        if op == "Identity":
            return shape
        if op == "Reshape":
            target = [int(d) for d in self.constant(node.inputs[1], "Reshape's shape")]
            allowzero = int(node.attributes.get("allowzero", 0))
            target = [shape[i] if d == 0 and not allowzero else d for i, d in enumerate(target)]
            if target.count(-1) == 1:
                known = int(np.prod([d for d in target if d != -1]))
                target[target.index(-1)] = size // max(known, 1)
            new = tuple(target)
        elif op in ("Squeeze", "Unsqueeze"):
            axes = ([int(a) for a in self.constant(node.inputs[1], f"{op}'s axes")] if len(node.inputs) > 1
                    else list(node.attributes.get("axes", [])))
            rank = len(shape) + (len(axes) if op == "Unsqueeze" else 0)
            axes = [a + rank if a < 0 else a for a in axes]
            if op == "Squeeze":
                new = tuple(d for i, d in enumerate(shape) if not (i in axes if axes else d == 1))
            else:
                dims = iter(shape)
                new = tuple(1 if i in axes else next(dims) for i in range(rank))
        else:  # Flatten
            axis = int(node.attributes.get("axis", 1))
            axis = axis + len(shape) if axis < 0 else axis
            new = (int(np.prod(shape[:axis])), int(np.prod(shape[axis:])))
        if int(np.prod(new)) != size:
            raise Unsupported(f"{op} of {list(shape)} to {list(new)}")
        return new

    def _concat(self, node: Node) -> None:
        operands = [self.value(name) for name in node.inputs]
        rank = len(operands[0][1])
        axis = int(node.attributes.get("axis", 0))
        axis = axis + rank if axis < 0 else axis
        for name, (_, s) in zip(node.inputs, operands):
            if len(s) != rank or any(d != 1 for d in s[:axis]) or s[axis + 1:] != operands[0][1][axis + 1:]:
                raise Unsupported(f"Concat on axis {axis} of {name!r} with shape {list(s)}")
        shape = (*operands[0][1][:axis], sum(s[axis] for _, s in operands), *operands[0][1][axis + 1:])
        out = self.new(node.outputs[0], shape)
        at = out
        for offset, s in operands:  # every dimension before the axis is 1: the pieces lie end to end
            n = int(np.prod(s))
            self.emit(OP_COPY, at, offset, n=n)
            at += n

    def _split(self, node: Node) -> None:
        """Pieces along an axis before which every dimension is 1: each piece is a run of
        the input's arena, named without a copy."""
        offset, shape = self.value(node.inputs[0])
        axis = int(node.attributes.get("axis", 0))
        axis = axis + len(shape) if axis < 0 else axis
        if any(d != 1 for d in shape[:axis]):
            raise Unsupported(f"Split on axis {axis} of {list(shape)}")
        if len(node.inputs) > 1 and node.inputs[1]:
            sizes = [int(v) for v in self.constant(node.inputs[1], "Split's sizes")]
        else:
            parts = len(node.outputs)
            sizes = [-(-shape[axis] // parts)] * (parts - 1)
            sizes.append(shape[axis] - sum(sizes))
        if sum(sizes) != shape[axis] or len(sizes) != len(node.outputs) or min(sizes) < 0:
            raise Unsupported(f"Split of {shape[axis]} into {sizes}")
        inner = int(np.prod(shape[axis + 1:]))
        for name, size in zip(node.outputs, sizes):
            self.values[name] = (offset, (*shape[:axis], size, *shape[axis + 1:]))
            offset += size * inner

    def _gemv(self, node: Node) -> None:
        x_offset, x_shape = self.value(node.inputs[0])
        if len(x_shape) != 2 or x_shape[0] != 1:
            raise Unsupported(f"{node.op_type} of an input of shape {list(x_shape)}")
        w = np.asarray(self.constant(node.inputs[1], f"{node.op_type}'s weight"), np.float32)
        half = self.halves.get(node.inputs[1])
        attrs = node.attributes
        if node.op_type == "Gemm":
            if int(attrs.get("transA", 0)):
                raise Unsupported("Gemm with transA")
            if int(attrs.get("transB", 0)):
                w, half = w.T, None if half is None else half.T
            if float(attrs.get("alpha", 1.0)) != 1.0:  # scaled weights are no longer the stored halves
                w, half = w * np.float32(attrs["alpha"]), None
        if w.ndim != 2 or w.shape[0] != x_shape[1]:
            raise Unsupported(f"{node.op_type} of {list(x_shape)} by a weight of shape {list(w.shape)}")
        n, m = w.shape
        bias = -1
        if node.op_type == "Gemm" and len(node.inputs) > 2 and node.inputs[2]:
            b = np.asarray(self.constant(node.inputs[2], "Gemm's bias"), np.float32) * np.float32(attrs.get("beta", 1.0))
            if b.size not in (1, m):
                raise Unsupported(f"Gemm's bias of shape {list(b.shape)} for {m} outputs")
            bias = self._alloc(m, np.broadcast_to(b.ravel(), (m,)))
        if half is None:
            code, weight = OP_GEMV, self._alloc(w.size, blocked(w).astype(np.float32))
        else:
            words = packed_halves(half)
            code, weight = OP_GEMV16, self._alloc(words.size, words)
        out = self.new(node.outputs[0], (1, m))
        self.emit(code, out, x_offset, weight, bias, n=n, m=m)

    def _reduce(self, node: Node, code: int) -> None:
        offset, shape = self.value(node.inputs[0])
        if len(node.inputs) > 1 and node.inputs[1]:
            axes = [int(a) for a in self.constant(node.inputs[1], f"{node.op_type}'s axes")]
        else:
            axes = list(node.attributes.get("axes", range(len(shape))))
        axes = sorted(a + len(shape) if a < 0 else a for a in axes)
        if any(shape[i] != 1 for i in range(len(shape)) if i not in axes):
            raise Unsupported(f"{node.op_type} over axes {axes} of {list(shape)}: more than one output")
        keep = int(node.attributes.get("keepdims", 1))
        out_shape = tuple(1 if i in axes else d for i, d in enumerate(shape) if keep or i not in axes)
        out = self.new(node.outputs[0], out_shape)
        self.emit(code, out, offset, n=int(np.prod(shape)))


def _check_extents(ops: np.ndarray, io: np.ndarray, obs_dim: int, act_dim: int, noise: int, size: int) -> None:
    """Every operand of every operation, and every slot serve_row touches, lies inside the arena: the C
    loop trusts its offsets, so a plan that would read or write past the arena is refused here."""
    def inside(offset: int, n: int, what: str) -> None:
        if offset < 0 or n < 0 or offset + n > size:
            raise Unsupported(f"{what} spans floats {offset}..{offset + n} of an arena of {size}")

    for k, (code, out, a, b, c, n, m, sa, sb) in enumerate(ops.tolist()):
        reads = n * sa if code < OP_GEMV else n
        if code in (OP_GEMV, OP_GEMV16):
            inside(b, n * m if code == OP_GEMV else (n * m + 1) // 2, f"operation {k}'s weight")
            if c >= 0:
                inside(c, m, f"operation {k}'s bias")
        elif code in BINARY.values():
            inside(b, max(n * sb, 1), f"operation {k}'s second operand")
        inside(a, max(reads, 1), f"operation {k}'s input")
        inside(out, m if code in (OP_GEMV, OP_GEMV16) else (1 if code in REDUCE.values() else n), f"operation {k}'s output")
    fields = dict(zip(IO_FIELDS, io.tolist()))
    for key, n in (("obs", obs_dim), ("noise", noise), ("prev_obs", obs_dim), ("prev_act", act_dim),
                   ("action", act_dim), ("q", 1), ("ood", 1), ("obs_low", obs_dim), ("obs_high", obs_dim),
                   ("act_low", act_dim), ("act_high", act_dim), ("act_mid", act_dim)):
        inside(fields[key], n, f"the {key} slot")


class NativeGraph:
    """A model's graph planned for batch 1, with the buffers of one served row. `run` is one graph
    evaluation on given inputs (the comparison with onnxruntime); `serve` is one served action."""

    def __init__(self, path: str | Path, obs_dim: int, act_dim: int, noise_shape: tuple[int, ...], *,
                 obs_low=None, obs_high=None, action_low, action_high):
        graph = read_graph(Path(path).read_bytes())
        if graph.inputs != list(C.INPUTS) or graph.outputs != list(C.OUTPUTS):
            raise Unsupported(f"inputs {graph.inputs} and outputs {graph.outputs}")
        planner = _Planner(graph, {C.OBSERVATION: (1, obs_dim), C.NOISE: (1, *noise_shape),
                                   C.PREV_OBSERVATION: (1, obs_dim), C.PREV_ACTION: (1, act_dim)})
        for node in graph.nodes:
            planner.lower(node)
        want = {C.ACTION: act_dim, C.Q_VALUE: 1, C.OOD_SCORE: 1}
        inputs = [(planner.values[n][0], int(np.prod(planner.values[n][1]))) for n in C.INPUTS]
        for name, size in want.items():
            if name not in planner.values or int(np.prod(planner.values[name][1])) != size:
                raise Unsupported(f"output {name} is not {size} values at batch 1")
            offset, shape = planner.values[name]
            if any(start <= offset < start + n for start, n in inputs):  # an input passed through: its own copy,
                planner.emit(OP_COPY, planner.new(name, shape), offset, n=size)  # which serve_row may rewrite
        has_bounds = obs_low is not None
        io = {"obs": planner.values[C.OBSERVATION][0], "noise": planner.values[C.NOISE][0],
              "prev_obs": planner.values[C.PREV_OBSERVATION][0], "prev_act": planner.values[C.PREV_ACTION][0],
              "action": planner.values[C.ACTION][0], "q": planner.values[C.Q_VALUE][0],
              "ood": planner.values[C.OOD_SCORE][0],
              "obs_low": planner._alloc(obs_dim, obs_low if has_bounds else np.zeros(obs_dim)),
              "obs_high": planner._alloc(obs_dim, obs_high if has_bounds else np.zeros(obs_dim)),
              "act_low": planner._alloc(act_dim, action_low), "act_high": planner._alloc(act_dim, action_high),
              "act_mid": planner._alloc(act_dim, (np.asarray(action_low) + np.asarray(action_high)) / 2),
              "obs_dim": obs_dim, "act_dim": act_dim, "has_bounds": int(has_bounds)}
        self.lib = _library()
        self.arena = np.concatenate(planner.chunks).astype(np.float32)
        self.ops = np.asarray([ints for ints, _ in planner.ops], np.int32).reshape(-1, OP_INTS)
        self.params = np.asarray([floats for _, floats in planner.ops], np.float32).reshape(-1, OP_FLOATS)
        self.io = np.asarray([io[k] for k in IO_FIELDS], np.int32)
        _check_extents(self.ops, self.io, obs_dim, act_dim, int(np.prod(noise_shape)), len(self.arena))

        def view(key: str, n: int) -> np.ndarray:
            return self.arena[io[key]:io[key] + n]

        self.obs, self.prev_obs, self.prev_act = view("obs", obs_dim), view("prev_obs", obs_dim), view("prev_act", act_dim)
        self.noise = view("noise", int(np.prod(noise_shape))).reshape(1, *noise_shape)
        self.action, self.q, self.ood = view("action", act_dim), view("q", 1), view("ood", 1)
        pointers = [a.ctypes.data for a in (self.arena, self.ops, self.params)]
        self._serve_args = (*pointers, len(self.ops), self.io.ctypes.data)
        self._check_args = (pointers[0], self.io.ctypes.data)
        self._check = self.lib.check_row
        self._kept = None  # the previous pair serve last left in the arena (a stream's prev, by identity)
        self._lock = threading.Lock()
        self._serve = self.lib.serve_row
        self._run = self.lib.run_plan

    def run(self, observation, noise, prev_observation, prev_action) -> tuple[np.ndarray, float, float]:
        """The graph's raw outputs for one row, as onnxruntime's session.run would give them."""
        with self._lock:
            self.obs[:], self.noise[:] = observation, noise
            self.prev_obs[:], self.prev_act[:] = prev_observation, prev_action
            self._kept = None  # the arena's previous pair is no stream's any more
            self._run(*self._serve_args[:4])
            return self.action.copy(), float(self.q[0]), float(self.ood[0])

    def differs_from(self, session, feeds: dict[str, np.ndarray], rtol: float, atol: float) -> str | None:
        """How the plan's outputs differ from `session`'s on the rows of `feeds` (None: they match, each
        output within rtol, and atol times its own scale)."""
        want = session.run(list(C.OUTPUTS), feeds)
        for i in range(len(feeds[C.OBSERVATION])):
            got = self.run(*(feeds[name][i] for name in C.INPUTS))
            for name, g, w in zip(C.OUTPUTS, got, (out[i] for out in want)):
                if not np.allclose(g, w, rtol=rtol, atol=atol * max(1.0, float(np.abs(w).max()))):
                    return (f"its {name} differs from onnxruntime's on trial row {i}: "
                            f"{np.asarray(g).tolist()} against {np.asarray(w).tolist()}")
        return None

    def serve(self, stream, observation: np.ndarray, kept: tuple[int, ...], oob_mode: int):
        """One served row of `stream` (a runtime.PolicyStream), its previous pair kept in shape `kept`:
        (action in that shape, q, ood), or None for an observation the checks refuse (nothing served, the
        stream's noise unmoved). The stream's previous pair, when it is the one this plan kept last, is
        in the arena already; any other is copied in. One row at a time: the arena is the plan's only
        buffer, so callers on several threads take turns (onnxruntime's session.run allows them)."""
        with self._lock:
            return self._serve_locked(stream, observation, kept, oob_mode)

    def _serve_locked(self, stream, observation: np.ndarray, kept: tuple[int, ...], oob_mode: int):
        self.obs[:] = observation
        code = self._check(*self._check_args, oob_mode)
        if code not in (0, OUTSIDE):  # NON_FINITE or OUT_OF_BOUNDS
            return None
        stream.rng.standard_normal(dtype=np.float32, out=self.noise)  # draw_noise's stream, drawn in place
        prev = stream.prev
        have_prev = prev is not None and prev[0].shape == kept
        if have_prev and prev is not self._kept:
            self.prev_obs[:], self.prev_act[:] = prev[0].reshape(-1), prev[1].reshape(-1)
        status = self._serve(*self._serve_args, not code & OUTSIDE, have_prev)
        action = self.action.reshape(kept[:-1] + (-1,))
        stream.prev = self._kept = (None if status == NON_FINITE_ACTION
                                    else (self.obs.reshape(kept).copy(), action.copy()))
        return action.copy(), float(self.q[0]), float(self.ood[0])
