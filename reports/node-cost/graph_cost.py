"""Where a one-step model's onnxruntime time goes at batch 1, one thread: a one-node graph (the cost
of a call), the actor alone, the whole graph, the whole graph with Mish as ONNX's `Mish` op, other
models' whole graphs (an earlier export of the same checkpoint), and what other students would cost
(random weights, the served student's input and output sizes: only the time is measured).
    .venv/bin/python reports/node-cost/graph_cost.py [MODEL.onnx [OTHER.onnx ...]]"""

import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

MISH = ["Min", "Exp", "Add", "Mul", "Add", "Div", "Mul"]  # the export's Mish, node by node


def p50s_us(models: list[bytes], rounds: int = 10, per_round: int = 300) -> list[float]:
    """Each model's p50 per call, timed in alternating rounds so that all share the machine's state
    (this VM's speed drifts by tens of percent within minutes)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.log_severity_level = 3
    sessions = [ort.InferenceSession(m, options, providers=["CPUExecutionProvider"]) for m in models]
    feeds = [{i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)
              for i in s.get_inputs()} for s in sessions]
    times = [[] for _ in sessions]
    for r in range(rounds):
        for session, feed, t in zip(sessions, feeds, times):
            for _ in range(200 if r == 0 else 20):
                session.run(None, feed)
            for _ in range(per_round):
                start = time.perf_counter()
                session.run(None, feed)
                t.append(time.perf_counter() - start)
    return [float(np.percentile(t, 50) * 1e6) for t in times]


def with_mish_op(model: onnx.ModelProto) -> onnx.ModelProto:
    nodes, out, i = list(model.graph.node), [], 0
    while i < len(nodes):
        if [n.op_type for n in nodes[i:i + len(MISH)]] == MISH:
            out.append(helper.make_node("Mish", [nodes[i].input[0]], [nodes[i + len(MISH) - 1].output[0]]))
            i += len(MISH)
        else:
            out.append(nodes[i])
            i += 1
    del model.graph.node[:]
    model.graph.node.extend(out)
    return model


def student(inputs: int, outputs: int, hidden: list[int], activation: str) -> onnx.ModelProto:
    """An MLP student written by the export's own GraphBuilder (Gemm per layer, Mish as the export writes
    it, or an activation onnxruntime fuses into Gemm; Clip), with random weights: only its time counts."""
    import torch

    from export.onnx_export import OPSET, GraphBuilder

    torch.manual_seed(0)
    sizes = [inputs, *hidden, outputs]
    layers = [torch.nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:])]
    g, h = GraphBuilder(), "x"
    for layer in layers[:-1]:
        h = g.linear(h, layer)
        h = g.mish(h) if activation == "Mish" else g.op(activation, h)
    g.nodes.append(helper.make_node("Clip", [g.linear(h, layers[-1]), g.const(-1.0), g.const(1.0)], ["y"]))
    graph = helper.make_graph(g.nodes, "student", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, inputs])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, outputs])], g.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    return model


def main(path: str, others: list[str]) -> None:
    full = onnx.load(path)
    obs_dim, act_dim = (d.dim_value for d in (full.graph.input[0].type.tensor_type.shape.dim[1],
                                              full.graph.output[0].type.tensor_type.shape.dim[1]))
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, obs_dim])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, obs_dim])
    identity = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
                                 opset_imports=[helper.make_opsetid("", 18)])
    actor = onnx.utils.Extractor(full).extract_model(["observation", "noise"], ["action"])
    rows = [("one Identity node", identity), ("actor alone", actor), ("whole graph", full),
            ("whole graph, Mish op", with_mish_op(onnx.load(path)))]
    rows += [(f"whole graph of {other}", onnx.load(other)) for other in others]
    for hidden, activation in (([256] * 3, "Mish"), ([256] * 3, "Relu"), ([256] * 2, "Relu"), ([128] * 2, "Relu")):
        rows.append((f"student {'x'.join(map(str, hidden))} {activation}", student(obs_dim + act_dim, act_dim,
                                                                                 hidden, activation)))
    print(f"# {path}")
    for (name, model), us in zip(rows, p50s_us([m.SerializeToString() for _, m in rows])):
        print(f"{name:60} {len(model.graph.node):3d} nodes  p50 {us:7.1f} us")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "models/halfcheetah-medium-dmgdp-onestep.onnx", sys.argv[2:])
