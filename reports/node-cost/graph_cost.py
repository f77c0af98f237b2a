"""Where a one-step model's onnxruntime time goes at batch 1, one thread: a one-node graph (the cost
of a call), the actor alone, the whole graph, and the whole graph with Mish as ONNX's `Mish` op.
    .venv/bin/python reports/node-cost/graph_cost.py [MODEL.onnx]"""

import sys
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

MISH = ["Min", "Exp", "Add", "Mul", "Add", "Div", "Mul"]  # the export's Mish, node by node


def p50_us(model: bytes, iters: int = 3000) -> float:
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)
             for i in session.get_inputs()}
    for _ in range(200):
        session.run(None, feeds)
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        session.run(None, feeds)
        times.append(time.perf_counter() - start)
    return float(np.percentile(times, 50) * 1e6)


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


def main(path: str) -> None:
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 17])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 17])
    identity = helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
                                 opset_imports=[helper.make_opsetid("", 18)])
    full = onnx.load(path)
    actor = onnx.utils.Extractor(full).extract_model(["observation", "noise"], ["action"])
    mish = with_mish_op(onnx.load(path))
    for name, model in (("one Identity node", identity), ("actor alone", actor), ("whole graph", full),
                        ("whole graph, Mish op", mish)):
        print(f"{name:22} {len(model.graph.node):3d} nodes  p50 {p50_us(model.SerializeToString()):7.1f} us")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "models/halfcheetah-medium-dmgdp-onestep.onnx")
