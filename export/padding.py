"""Pad every convolution's channel counts to a multiple of 8, without retraining (ImLoc's RoMa trick:
tensor-core and SIMD kernels want aligned channels).

Done as a rewrite of the exported ONNX graph, so it works for any model whatever its Python structure:
- a Conv's output channels are padded with zero filters (and zero bias): the extra channels are 0;
- the padded tensor flows on through channel-wise ops (BatchNormalization/InstanceNormalization with
  neutral parameters, activations, pooling, elementwise ops between tensors padded alike or with a scalar);
- a Conv reading a padded tensor gets zero input weights for the extra channels, so their values never
  matter; a Conv whose input has an unaligned channel count that is not padded (the first conv on a
  1- or 3-channel image) gets a zero channel Pad in front of it;
- anything else that reads a padded tensor (Resize, Reshape, Concat, graph outputs, ...) reads it
  through a Slice back to the real channels, so the graph's results are unchanged.
Supported convs: group 1 and depthwise (group = channels, one filter per group). Other grouped convs,
and convs whose weights are not constants, raise ModelError (the pass never guesses).
"""

from __future__ import annotations

import numpy as np
import onnx
from imloc.core.errors import ModelError
from onnx import helper, numpy_helper

MULTIPLE = 8
CHANNELWISE_UNARY = {
    "Relu", "LeakyRelu", "Sigmoid", "Tanh", "Elu", "Selu", "Gelu", "HardSigmoid", "HardSwish", "Softplus",
    "Erf", "Abs", "Neg", "Exp", "Identity", "Dropout", "Clip", "MaxPool", "AveragePool", "Sqrt", "Reciprocal",
}
ELEMENTWISE_BINARY = {"Add", "Sub", "Mul", "Div", "Max", "Min"}
NORM_PARAMS = {"BatchNormalization": (1.0, 0.0, 0.0, 1.0), "InstanceNormalization": (1.0, 0.0)}


def ceil_to(n: int, multiple: int = MULTIPLE) -> int:
    return -(-n // multiple) * multiple


def pad_axis(a: np.ndarray, axis: int, size: int, value: float = 0.0) -> np.ndarray:
    widths = [(0, 0)] * a.ndim
    widths[axis] = (0, size - a.shape[axis])
    return np.pad(a, widths, constant_values=value)


class _Graph:
    """Constant lookup and unique-name initializer creation for one graph."""

    def __init__(self, graph: onnx.GraphProto):
        self.graph = graph
        self.inits = {t.name: t for t in graph.initializer}
        self.constants = {
            n.output[0]: n for n in graph.node if n.op_type == "Constant" and n.attribute and n.attribute[0].t.dims
        }
        self.scalar_constants = {
            n.output[0] for n in graph.node if n.op_type == "Constant" and n.attribute and not n.attribute[0].t.dims
        }
        # a module called twice (XFeat* runs the backbone per scale) shares weights through Identity nodes
        self.identity = {n.output[0]: n.input[0] for n in graph.node if n.op_type == "Identity"}
        self.counter = 0
        self.padded_copies: dict[tuple, str] = {}

    def array(self, name: str) -> np.ndarray | None:
        while name in self.identity and name not in self.inits:
            name = self.identity[name]
        if name in self.inits:
            return numpy_helper.to_array(self.inits[name])
        if name in self.constants:
            return numpy_helper.to_array(self.constants[name].attribute[0].t)
        return None

    def is_scalar(self, name: str) -> bool:
        if name in self.scalar_constants:
            return True
        a = self.array(name)
        return a is not None and a.size == 1

    def add(self, base: str, array: np.ndarray) -> str:
        self.counter += 1
        name = f"{base}__pad{MULTIPLE}_{self.counter}"
        self.graph.initializer.append(numpy_helper.from_array(array, name))
        return name

    def add_padded(self, source: str, array: np.ndarray, fill: float = 0.0) -> str:
        """`add` for a padded copy of initializer `source`: weights shared by several nodes (a module run twice)
        stay one initializer after padding (RoMa's VGG and refiners had megabytes of duplicates: RESULTS "Figures
        from comments")."""
        key = (source, array.shape, fill)
        if key not in self.padded_copies:
            self.padded_copies[key] = self.add(source, array)
        return self.padded_copies[key]


def bypass_identity_weights(model: onnx.ModelProto) -> onnx.ModelProto:
    """Point consumers of `Identity(initializer)` at the initializer itself. The TorchScript exporter emits
    such Identity nodes for weights used twice (RoMa's VGG, projections and refiners run in the coarse and
    the upsampling pass), and the padding pass only pads convs whose weights are constants."""
    inits = {t.name for t in model.graph.initializer}
    alias = {n.output[0]: n.input[0] for n in model.graph.node if n.op_type == "Identity" and n.input[0] in inits}
    if not alias:
        return model
    outputs = {o.name for o in model.graph.output}
    keep = [n for n in model.graph.node if not (n.op_type == "Identity" and n.output[0] in alias
                                                 and n.output[0] not in outputs)]
    for node in keep:
        for i, name in enumerate(node.input):
            if name in alias and name not in outputs:
                node.input[i] = alias[name]
    del model.graph.node[:]
    model.graph.node.extend(keep)
    return model


def pad_conv_channels(model: onnx.ModelProto, multiple: int = MULTIPLE) -> tuple[onnx.ModelProto, int]:
    """Return (padded copy of `model`, number of Conv nodes changed). See the module docstring."""
    model = bypass_identity_weights(onnx.ModelProto.FromString(model.SerializeToString()))
    graph = model.graph
    g = _Graph(graph)
    padded: dict[str, tuple[int, int, str]] = {}  # real tensor name -> (channels, padded channels, padded name)
    input_pads: dict[tuple[str, int], str] = {}
    needs_slice: set[str] = set()
    nodes: list[onnx.NodeProto] = []
    changed = 0

    def mark_padded(node: onnx.NodeProto, c: int, p: int) -> None:
        out = node.output[0]
        padded[out] = (c, p, f"{out}__padded")
        node.output[0] = padded[out][2]

    for node in graph.node:
        op = node.op_type
        ins = list(node.input)
        if op == "Conv":
            changed += _pad_conv(node, g, padded, input_pads, nodes, multiple, mark_padded)
        elif op in NORM_PARAMS and ins[0] in padded:
            c, p, pname = padded[ins[0]]
            node.input[0] = pname
            for i, fill in enumerate(NORM_PARAMS[op], start=1):
                a = g.array(ins[i])
                if a is None or a.shape != (c,):
                    raise ModelError(f"{op} {node.name}: parameter {ins[i]} is not a constant of {c} channels")
                node.input[i] = g.add_padded(ins[i], pad_axis(a, 0, p, fill), fill)
            mark_padded(node, c, p)
        elif op in CHANNELWISE_UNARY and ins and ins[0] in padded and len(node.output) == 1:
            c, p, pname = padded[ins[0]]
            node.input[0] = pname
            mark_padded(node, c, p)
        elif op in ELEMENTWISE_BINARY and any(i in padded for i in ins) and _binary_ok(ins, padded, g):
            c, p = next(padded[i][:2] for i in ins if i in padded)
            for j, i in enumerate(ins):
                if i in padded:
                    node.input[j] = padded[i][2]
            mark_padded(node, c, p)
        else:
            needs_slice.update(i for i in ins if i in padded)
        nodes.append(node)
    needs_slice.update(o.name for o in graph.output if o.name in padded)

    by_padded_name = {pname: (real, c) for real, (c, p, pname) in padded.items()}
    final: list[onnx.NodeProto] = []
    for node in nodes:
        final.append(node)
        for out in node.output:
            if out in by_padded_name and by_padded_name[out][0] in needs_slice:
                real, c = by_padded_name[out]
                starts = g.add("slice_starts", np.array([0], np.int64))
                ends = g.add("slice_ends", np.array([c], np.int64))
                axes = g.add("slice_axes", np.array([1], np.int64))
                final.append(helper.make_node("Slice", [out, starts, ends, axes], [real], name=f"{real}/unpad"))
    del graph.node[:]
    graph.node.extend(final)
    # drop the unpadded originals of replaced weights
    used = {i for n in graph.node for i in n.input} | {o.name for o in graph.output}
    unused = [t for t in graph.initializer if t.name not in used]
    for t in unused:
        graph.initializer.remove(t)
    return model, changed


def _binary_ok(ins: list[str], padded: dict, g: _Graph) -> bool:
    """Elementwise op keeps the padding if every non-scalar input is padded the same way."""
    shapes = set()
    for i in ins:
        if i in padded:
            shapes.add(padded[i][:2])
        elif not g.is_scalar(i):
            return False
    return len(shapes) == 1


def _pad_conv(node, g: _Graph, padded, input_pads, nodes, multiple, mark_padded) -> int:
    ins = list(node.input)
    w = g.array(ins[1])
    if w is None:
        raise ModelError(f"Conv {node.name}: weight {ins[1]} is not a constant; cannot pad")
    bias = g.array(ins[2]) if len(ins) > 2 and ins[2] else None
    group = next((a.i for a in node.attribute if a.name == "group"), 1)
    cout, cin_g = w.shape[:2]
    x = ins[0]
    depthwise = group > 1 and cin_g == 1 and cout == group
    if group > 1 and not depthwise:
        raise ModelError(f"Conv {node.name}: grouped conv (group={group}) is not supported by the padding pass")
    cin = group if depthwise else cin_g
    before = (w.shape, None if bias is None else bias.shape)

    # input side
    if x in padded:
        c, p, pname = padded[x]
        if c != cin:
            raise ModelError(f"Conv {node.name}: expects {cin} input channels, tensor has {c}")
        node.input[0] = pname
    elif cin % multiple:
        p = ceil_to(cin, multiple)
        key = (x, p)
        if key not in input_pads:
            rank = w.ndim
            pads = [0] * (2 * rank)
            pads[rank + 1] = p - cin
            pads_name = g.add("channel_pads", np.array(pads, np.int64))
            out = f"{x}__chpad{p}"
            nodes.append(helper.make_node("Pad", [x, pads_name], [out], name=f"{out}/pad", mode="constant"))
            input_pads[key] = out
        node.input[0] = input_pads[key]
    else:
        p = cin

    if depthwise:
        if p != cout:
            w = pad_axis(w, 0, p)
            bias = None if bias is None else pad_axis(bias, 0, p)
            for a in node.attribute:
                if a.name == "group":
                    a.i = p
            mark_padded(node, cout, p)
    else:
        if p != cin_g:
            w = pad_axis(w, 1, p)
        pout = ceil_to(cout, multiple)
        if pout != cout:
            w = pad_axis(w, 0, pout)
            bias = None if bias is None else pad_axis(bias, 0, pout)
            mark_padded(node, cout, pout)
    if (w.shape, None if bias is None else bias.shape) == before:
        return 0
    node.input[1] = g.add_padded(ins[1], w)
    if bias is not None:
        node.input[2] = g.add_padded(ins[2], bias)
    return 1


def misaligned_convs(model: onnx.ModelProto, multiple: int = MULTIPLE) -> list[tuple[str, int, int]]:
    """(node name, out channels, in channels) of every Conv whose weight is not a multiple of `multiple`
    on either side (in channels = per-group channels x groups)."""
    g = _Graph(model.graph)
    bad = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        w = g.array(node.input[1])
        if w is None:
            bad.append((node.name, -1, -1))
            continue
        group = next((a.i for a in node.attribute if a.name == "group"), 1)
        cout, cin = w.shape[0], w.shape[1] * group
        if cout % multiple or cin % multiple:
            bad.append((node.name, cout, cin))
    return bad
