"""The gesture model as one plain ONNX graph (opset 17): preprocessing + MLP + temperature + direction rules.

Built node by node with onnx.helper: it mirrors shape_model.shape_features / combine_shapes line by line (the
trainer checks the two agree), the bytes depend only on the weights, and torch's exporters need extra packages.
Node and initialiser names are numbered in the order they are made, so the same weights always give the same bytes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from offline import shape_model as S
from services.vision_worker import features as F
from services.vision_worker.classifier import LABELS_FILE, MODEL_FILE
from shared.vocabulary import GESTURES


class _Graph:
    """The nodes and initialisers of the graph being built, and the helpers that add them."""

    def __init__(self) -> None:
        self.nodes: list = []
        self.inits: list = []
        self.counter = 0

    def const(self, value: np.ndarray | float | list, dtype: type = np.float32) -> str:
        from onnx import numpy_helper

        self.counter += 1
        name = f"c{self.counter}"
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, kind: str, *inputs: str, **attrs: Any) -> str:  # ONNX node attributes, of any type
        from onnx import helper

        self.counter += 1
        out = f"t{self.counter}"
        self.nodes.append(helper.make_node(kind, list(inputs), [out], **attrs))
        return out

    def col(self, t: str, idx: int | list[int]) -> str:
        return self.op("Gather", t, self.const(idx if isinstance(idx, list) else [idx], np.int64), axis=1)

    def unit(self, dx: str, dy: str) -> tuple[str, str]:
        op = self.op
        n = op("Add", op("Sqrt", op("Add", op("Mul", dx, dx), op("Mul", dy, dy))), self.const(S.EPS))
        return op("Div", dx, n), op("Div", dy, n)

    def sigmoid_of(self, t: str, k: float) -> str:
        return self.op("Sigmoid", self.op("Mul", t, self.const(k)))

    def cols(self, t: str, lo: int, hi: int) -> str:
        return self.op("Slice", t, self.const([lo], np.int64), self.const([hi], np.int64),
                       self.const([1], np.int64))


def _shape_features(g: _Graph) -> tuple[str, str, str]:
    """The shape features of the input rows (shape_model.shape_features), and the rows' own x and y."""
    op, const, col = g.op, g.const, g.col
    kz = g.cols("features", 0, F.N_FEATURES)
    zin = g.cols("features", F.N_FEATURES, F.N_FEATURES + F.N_Z)
    zflag = g.cols("features", F.N_INPUT - 1, F.N_INPUT)
    pts = op("Reshape", kz, const([-1, 21, 2], np.int64))
    x = op("Squeeze", op("Gather", pts, const([0], np.int64), axis=2), const([2], np.int64))
    y = op("Squeeze", op("Gather", pts, const([1], np.int64), axis=2), const([2], np.int64))
    ax, ay = col(x, 9), col(y, 9)
    cx, cy = op("Sub", col(x, 5), col(x, 17)), op("Sub", col(y, 5), col(y, 17))
    cross = op("Sub", op("Mul", ax, cy), op("Mul", ay, cx))
    s = op("Where", op("Less", cross, const(0.0)), const(-1.0), const(1.0))
    xf = op("Mul", x, s)
    ux, uy = g.unit(op("Mul", ax, s), ay)
    xc = op("Add", op("Mul", xf, op("Neg", uy)), op("Mul", y, ux))
    yc = op("Neg", op("Add", op("Mul", xf, ux), op("Mul", y, uy)))
    r = op("Sqrt", op("Add", op("Mul", xc, xc), op("Mul", yc, yc)))
    m = op("Add", op("ReduceMax", r, axes=[1], keepdims=1), const(S.EPS))
    xc, yc = op("Div", xc, m), op("Div", yc, m)
    i = [a for a, _ in S.TIP_PAIRS]
    j = [b for _, b in S.TIP_PAIRS]
    ddx = op("Sub", col(xc, i), col(xc, j))
    ddy = op("Sub", col(yc, i), col(yc, j))
    d = op("Sqrt", op("Add", op("Mul", ddx, ddx), op("Mul", ddy, ddy)))
    zc = op("Mul", op("Div", zin, m), zflag)
    return op("Concat", xc, yc, d, zc, zflag, axis=1), x, y


def _shape_probabilities(g: _Graph, model: object, feats: str, temperature: float) -> str:
    """The MLP (or an ensemble's members, a list of them as the trainer's fit returns, their logits averaged), then
    temperature and softmax over the shapes."""
    import torch

    members: list[Any] = [model] if isinstance(model, torch.nn.Module) else list(model)  # type: ignore[call-overload]
    h, member_logits = feats, []
    for member in members:
        h = feats
        linears = [mod for mod in member if isinstance(mod, torch.nn.Linear)]
        for k, lin in enumerate(linears):
            w = g.const(lin.weight.detach().numpy())
            b = g.const(lin.bias.detach().numpy())
            h = g.op("Gemm", h, w, b, transB=1)
            if k < len(linears) - 1:
                h = g.op("Relu", h)
        member_logits.append(h)
    if len(member_logits) > 1:  # the members' mean logit (as the trainer's logits)
        h = g.op("Div", g.op("Sum", *member_logits), g.const(float(len(member_logits))))
    return g.op("Softmax", g.op("Div", h, g.const(temperature)), axis=1)


def _label_probabilities(g: _Graph, shape_p: str, x: str, y: str, n_classes: int) -> list[str]:
    """The direction rules (shape_model.direction_gates / combine_shapes): one column per label."""
    op, const, col, unit = g.op, g.const, g.col, g.unit
    _, pay = unit(col(x, 9), col(y, 9))
    palm_up = g.sigmoid_of(op("Sub", op("Neg", pay), const(math.cos(math.radians(S.PALM_MAX_DEG)))), S.GATE_K)
    pcx = op("ReduceMean", col(x, list(S.PALM_CENTRE)), axes=[1], keepdims=1)
    pcy = op("ReduceMean", col(y, list(S.PALM_CENTRE)), axes=[1], keepdims=1)
    tx, ty = unit(op("Sub", col(x, 4), pcx), op("Sub", col(y, 4), pcy))
    thumb = op(
        "Softmax",
        op("Mul", op("Concat", op("Neg", ty), op("Add", op("Abs", tx), const(S.THUMB_SIDE_BIAS)), ty, axis=1),
           const(S.GATE_K)),
        axis=1,
    )
    dx, dy = unit(op("Sub", col(x, 8), col(x, 5)), op("Sub", col(y, 8), col(y, 5)))
    point = op("Softmax", op("Mul", op("Concat", op("Neg", dy), op("Abs", dx), dy, axis=1), const(S.GATE_K)), axis=1)
    left = g.sigmoid_of(dx, -S.LEFT_RIGHT_K)
    one = const(1.0)
    sp = [col(shape_p, k) for k in range(len(S.SHAPES))]
    palm, fist, th, pt, vic, oth = sp
    not_up = op("Sub", one, palm_up)
    side = op("Mul", pt, col(point, 1))
    outs = [
        op("Mul", palm, palm_up),
        fist,
        op("Mul", th, col(thumb, 0)),
        op("Mul", th, col(thumb, 2)),
        op("Mul", pt, col(point, 0)),
        op("Mul", vic, palm_up),
        op("Mul", side, left),
        op("Mul", side, op("Sub", one, left)),
        op(
            "Add",
            op("Add", oth, op("Mul", op("Add", palm, vic), not_up)),
            op("Add", op("Mul", th, col(thumb, 1)), op("Mul", pt, col(point, 2))),
        ),
    ]
    # User classes (skyhand train --extra): their shape probability as it is.
    if n_classes > len(GESTURES):
        outs.append(g.cols(shape_p, len(S.SHAPES), len(S.SHAPES) + n_classes - len(GESTURES)))
    return outs


def export_onnx(model: object, temperature: float, path: Path, n_classes: int = len(GESTURES)) -> bytes:
    """Write the whole model as one ONNX graph to `path`; returns its bytes."""
    import onnx
    from onnx import TensorProto, helper

    g = _Graph()
    feats, x, y = _shape_features(g)
    shape_p = _shape_probabilities(g, model, feats, temperature)
    outs = _label_probabilities(g, shape_p, x, y, n_classes)
    g.nodes.append(helper.make_node("Concat", outs, ["probs"], axis=1))
    graph = helper.make_graph(
        g.nodes,
        "skyhand_gesture_shape_mlp",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", F.N_INPUT])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", n_classes])],
        initializer=g.inits,
    )
    onnx_model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="skyhand-train", ir_version=8
    )
    onnx_model.doc_string = (
        "kz42+z hand landmarks -> invariant shape features -> MLP (temperature-scaled) -> direction rules -> "
        "label probabilities; labels in gesture_labels.json, details in gesture_model_card.json"
    )
    onnx.checker.check_model(onnx_model, full_check=True)
    data = onnx_model.SerializeToString(deterministic=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return data


def write_model(out_dir: Path, model: object, temperature: float, classes: Sequence[str] = GESTURES) -> Path:
    """The ONNX graph and its labels file in `out_dir`; returns the graph's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / MODEL_FILE
    export_onnx(model, temperature, onnx_path, len(classes))
    (out_dir / LABELS_FILE).write_text(json.dumps(list(classes), indent=2) + "\n", encoding="utf-8")
    return onnx_path
