"""Tiny ONNX models that chiro-segnet's tests load (`crates/segnet/tests/data/`), built
with the onnx helper alone (no torch):

- `softmax5.onnx`: image [batch, 3, 4, 6] -> probs [batch, 5, 4, 6] = softmax(W x + b) with a
  fixed 1x1 convolution, so the test can compute the expected output by hand;
- `rank3.onnx`: input of rank 3, which a segmentation model cannot be;
- `two_inputs.onnx`: two inputs.

    python -m batnet.fixtures
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OUT = Path(__file__).resolve().parents[2] / "crates" / "segnet" / "tests" / "data"
H, W, CLASSES = 4, 6, 5
# Rows: classes; columns: R, G, B weights. Chosen so that argmax depends on the colour.
WEIGHTS = np.array(
    [[4, 0, 0], [0, 4, 0], [0, 0, 4], [2, 2, 2], [-3, -3, -3]], dtype=np.float32
)
BIAS = np.array([0.0, 0.1, 0.2, -1.0, 1.5], dtype=np.float32)


def save(graph, name: str) -> None:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(OUT / name))


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 3, H, W])
    probs = helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", CLASSES, H, W])
    w = numpy_helper.from_array(WEIGHTS.reshape(CLASSES, 3, 1, 1), "w")
    b = numpy_helper.from_array(BIAS, "b")
    nodes = [
        helper.make_node("Conv", ["image", "w", "b"], ["logits"]),
        helper.make_node("Softmax", ["logits"], ["probs"], axis=1),
    ]
    save(helper.make_graph(nodes, "softmax5", [image], [probs], [w, b]), "softmax5.onnx")
    labels = {"classes": [{"id": i, "name": f"c{i}", "color": [40 * i, 255 - 40 * i, 7 * i],
                           "role": r} for i, r in enumerate(["wall", "floor", "sky", "other", "person"])],
              "ignore_id": 255}
    (OUT / "softmax5.labels.json").write_text(json.dumps(labels, indent=2) + "\n")

    x3 = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, W])
    y3 = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, W])
    save(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "rank3", [x3], [y3]), "rank3.onnx")
    (OUT / "rank3.labels.json").write_text((OUT / "softmax5.labels.json").read_text())

    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [1, 3, H, W])
    c = helper.make_tensor_value_info("c", TensorProto.FLOAT, [1, 3, H, W])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, H, W])
    save(helper.make_graph([helper.make_node("Add", ["a", "c"], ["y"])], "two_inputs", [a, c], [y]), "two_inputs.onnx")
    (OUT / "two_inputs.labels.json").write_text((OUT / "softmax5.labels.json").read_text())
    print(f"wrote fixtures to {OUT}")


if __name__ == "__main__":
    main()
