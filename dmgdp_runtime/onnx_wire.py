"""The part of an ONNX file a graph executor needs (nodes, attributes, initializers), read from the
protobuf wire format with the standard library and numpy: the torch-free runtime does not depend on
the `onnx` package. Field numbers are onnx.proto3's; anything this reader does not know is skipped,
and a malformed file raises WireError.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np


class WireError(ValueError):
    """Bytes that are not a well-formed ONNX protobuf message, or a tensor this reader cannot decode."""


# TensorProto.DataType values this reader decodes
_DTYPES = {1: np.float32, 6: np.int32, 7: np.int64, 10: np.float16, 11: np.float64}


@dataclass
class Node:
    op_type: str
    inputs: list[str]
    outputs: list[str]
    attributes: dict[str, object] = field(default_factory=dict)
    domain: str = ""


@dataclass
class Graph:
    nodes: list[Node]
    initializers: dict[str, np.ndarray]
    inputs: list[str]
    outputs: list[str]


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise WireError("truncated varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise WireError("varint longer than 10 bytes")


def _fields(buf: memoryview):
    """(field number, wire type, value) of each field: an int for varints, bytes for the rest."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise WireError(f"unsupported wire type {wire} (field {number})")
        if pos > len(buf):
            raise WireError(f"field {number} runs past the end of its message")
        yield number, wire, value


def _signed(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


def _packed_varints(value, wire: int) -> list[int]:
    if wire == 0:
        return [_signed(value)]
    out, pos = [], 0
    while pos < len(value):
        v, pos = _varint(value, pos)
        out.append(_signed(v))
    return out


def _packed_floats(value, wire: int) -> list[float]:
    raw = bytes(value)
    return list(struct.unpack(f"<{len(raw) // 4}f", raw)) if wire == 2 else [struct.unpack("<f", raw)[0]]


def _tensor(buf) -> tuple[str, np.ndarray]:
    name, dims, dtype, raw = "", [], 1, None
    floats: list[float] = []
    ints: list[int] = []
    for number, wire, value in _fields(buf):
        if number == 1:
            dims += _packed_varints(value, wire)
        elif number == 2:
            dtype = value
        elif number == 4:
            floats += _packed_floats(value, wire)
        elif number in (5, 7):
            ints += _packed_varints(value, wire)
        elif number == 8:
            name = bytes(value).decode()
        elif number == 9:
            raw = bytes(value)
        elif number == 14 and value == 1:
            raise WireError(f"tensor {name or '?'} keeps its data in an external file")
    if dtype not in _DTYPES:
        raise WireError(f"tensor {name or '?'} has data type {dtype}, which this reader does not decode")
    np_type = np.dtype(_DTYPES[dtype]).newbyteorder("<")
    if raw is not None:
        array = np.frombuffer(raw, np_type)
    elif dtype == 10:  # float16 outside raw_data: each value's bits in int32_data
        array = np.asarray(ints, np.uint16).view(np.float16)
    else:
        array = np.asarray(floats if np_type.kind == "f" else ints, np_type)
    size = int(np.prod(dims)) if dims else 1
    if array.size != size:
        raise WireError(f"tensor {name or '?'} holds {array.size} values for dims {dims}")
    return name, array.astype(np_type.newbyteorder("="), copy=True).reshape(dims)


def _attribute(buf) -> tuple[str, object]:
    name, value_of = "", {}
    for number, wire, value in _fields(buf):
        if number == 1:
            name = bytes(value).decode()
        elif number == 2:
            value_of["f"] = struct.unpack("<f", bytes(value))[0]
        elif number == 3:
            value_of["i"] = _signed(value)
        elif number == 4:
            value_of["s"] = bytes(value).decode(errors="replace")
        elif number == 5:
            value_of["t"] = _tensor(value)[1]
        elif number == 7:
            value_of.setdefault("floats", []).extend(_packed_floats(value, wire))
        elif number == 8:
            value_of.setdefault("ints", []).extend(_packed_varints(value, wire))
        elif number == 6:
            value_of["g"] = None  # a subgraph: recorded, not read
    if len(value_of) != 1:
        raise WireError(f"attribute {name!r} has {len(value_of)} values")
    return name, next(iter(value_of.values()))


def _node(buf) -> Node:
    node = Node("", [], [])
    for number, _, value in _fields(buf):
        if number == 1:
            node.inputs.append(bytes(value).decode())
        elif number == 2:
            node.outputs.append(bytes(value).decode())
        elif number == 4:
            node.op_type = bytes(value).decode()
        elif number == 5:
            key, attr = _attribute(value)
            node.attributes[key] = attr
        elif number == 7:
            node.domain = bytes(value).decode()
    return node


def _value_info_name(buf) -> str:
    return next((bytes(v).decode() for n, _, v in _fields(buf) if n == 1), "")


def read_graph(data: bytes) -> Graph:
    """The main graph of an ONNX model file's bytes."""
    view = memoryview(data)
    graph = next((value for number, wire, value in _fields(view) if number == 7 and wire == 2), None)
    if graph is None:
        raise WireError("no graph in the model")
    nodes, initializers, inputs, outputs = [], {}, [], []
    for number, _, value in _fields(graph):
        if number == 1:
            nodes.append(_node(value))
        elif number == 5:
            name, array = _tensor(value)
            initializers[name] = array
        elif number == 11:
            inputs.append(_value_info_name(value))
        elif number == 12:
            outputs.append(_value_info_name(value))
        elif number == 15:
            raise WireError("sparse initializers are not read")
    return Graph(nodes, initializers, inputs, outputs)
