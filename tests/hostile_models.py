"""Hostile models for the runtime's and the node's tests: a tiny trained policy and copies whose
metadata lies or whose graph goes wrong on some inputs."""

from __future__ import annotations

import json

import numpy as np
import onnx

from dmgdp_runtime import contract as C
from export.onnx_export import export_checkpoint
from tests.helpers import train_tiny

OBS_DIM = 7


def edited(model: onnx.ModelProto, path, **meta) -> str:
    """A copy of `model` with metadata keys replaced (what a careless or hostile user hands the node)."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    props = {p.key: p.value for p in copy.metadata_props}
    props.update(meta)
    del copy.metadata_props[:]
    onnx.helper.set_model_props(copy, props)
    onnx.save(copy, str(path))
    return str(path)


def nan_below(model: onnx.ModelProto, path, threshold: float) -> str:
    """A copy of `model` whose action is NaN whenever an observation component is below `threshold` (a
    model that goes wrong on some inputs): action = action + (0 * sqrt(observation - threshold)) @ 0."""
    copy = onnx.ModelProto()
    copy.CopyFrom(model)
    graph = copy.graph
    last = next(n for n in graph.node if C.ACTION in n.output)
    last.output[list(last.output).index(C.ACTION)] = "action_raw"
    act_dim = int({p.key: p.value for p in copy.metadata_props}[C.META_ACT_DIM])
    graph.initializer.extend([onnx.numpy_helper.from_array(np.zeros((OBS_DIM, act_dim), np.float32), "zeros_sa"),
                              onnx.numpy_helper.from_array(np.zeros((), np.float32), "zero"),
                              onnx.numpy_helper.from_array(np.float32(threshold), "threshold")])
    graph.node.extend([
        onnx.helper.make_node("Sub", [C.OBSERVATION, "threshold"], ["obs_shifted"]),
        onnx.helper.make_node("Sqrt", ["obs_shifted"], ["obs_sqrt"]),
        onnx.helper.make_node("Mul", ["obs_sqrt", "zero"], ["nan_or_zero"]),
        onnx.helper.make_node("MatMul", ["nan_or_zero", "zeros_sa"], ["poison"]),
        onnx.helper.make_node("Add", ["action_raw", "poison"], [C.ACTION]),
    ])
    onnx.save(copy, str(path))
    return str(path)


def build_models(root) -> dict[str, str]:
    """The tiny model in its K = 4 and K = 1 forms, and copies with lying or hostile metadata or graphs."""
    paths = {"k4": root / "k4.onnx", "k1": root / "k1.onnx"}
    ckpt = train_tiny(root / "run")
    export_checkpoint(ckpt, paths["k4"], candidates=4, unbounded=True)
    export_checkpoint(ckpt, paths["k1"], candidates=1, unbounded=True)
    base = onnx.load(str(paths["k1"]))
    bounds = json.dumps({"low": [-2.0] * OBS_DIM, "high": [2.0] * OBS_DIM})
    paths["bounded"] = edited(base, root / "bounded.onnx", **{C.META_OBS_BOUNDS: bounds})
    paths["n4"] = edited(base, root / "n4.onnx", **{C.META_N_TIMESTEPS: "4"})  # the graph has N = 5
    paths["k7"] = edited(onnx.load(str(paths["k4"])), root / "k7.onnx", **{C.META_CANDIDATES: "7"})
    paths["act2"] = edited(base, root / "act2.onnx", **{C.META_ACT_DIM: "2", C.META_ACTION_LOW: "[-1, -1]",
                                                         C.META_ACTION_HIGH: "[1, 1]"})
    paths["garbled"] = edited(base, root / "garbled.onnx", **{C.META_ACTION_LOW: "[-1, oops"})
    # NaN far outside the trial's points (within +-1 of zero for a model without bounds): it loads
    paths["refs"] = edited(base, root / "refs.onnx", **{C.META_REF_SCORES: "5"})  # a number, not two
    paths["k_huge"] = edited(onnx.load(str(paths["k4"])), root / "k_huge.onnx", **{C.META_CANDIDATES: str(10**12)})
    paths["nan"] = nan_below(base, root / "nan.onnx", -1.5)
    paths["nan_often"] = nan_below(base, root / "nan_often.onnx", 0.0)  # NaN on half the data: refused
    data_range = json.dumps({"low": [-2.0, -1.0, 0.0], "high": [2.0, 1.0, 1.0]})  # the tiny data's action box
    paths["ranged"] = edited(base, root / "ranged.onnx", **{C.META_DATA_ACTION_RANGE: data_range})
    narrow_range = json.dumps({"low": [-1.0, -0.5, 0.25], "high": [1.0, 0.5, 0.75]})  # data that never filled the box
    paths["narrow"] = edited(base, root / "narrow.onnx", **{C.META_DATA_ACTION_RANGE: narrow_range})
    paths["wide"] = edited(base, root / "wide.onnx", **{C.META_DATA_ACTION_RANGE: data_range,
                                                         C.META_ACTION_LOW: json.dumps([-1e30] * 3),
                                                         C.META_ACTION_HIGH: json.dumps([1e30] * 3)})
    return {k: str(v) for k, v in paths.items()}
