"""Write the committed reference that the torch-free CI tests check a shipped ONNX model
against: PyTorch's own output (the exported weights, BN-folded and rounded exactly as in the
file) on a synthetic input and on one CamVid val image, sampled at fixed pixels, plus the
full label image, plus the val mIoU measured with ONNX Runtime.

    python -m batnet.reference --checkpoint RUN/best.pt --onnx ../models/batnet-tiny-camvid.onnx
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from PIL import Image

from .data import camvid_pairs, camvid_root, load_pair, synthetic_image, to_chw_float
from .evaluate import evaluate_onnx
from .export import WithSoftmax, fold_batchnorms, load_inference_model, round_weights_fp16
from .labels import CAMVID_NAMES

SAMPLES = 256
VAL_IMAGE = "0016E5_07959.png"
TESTS_DATA = Path(__file__).resolve().parents[1] / "tests" / "data"


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--onnx", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    proto = onnx.load(str(args.onnx))
    meta = {p.key: p.value for p in proto.metadata_props}
    model = load_inference_model(args.checkpoint)
    fold_batchnorms(model)
    if meta.get("chiro.weights") == "fp16":
        round_weights_fp16(model)
    net = WithSoftmax(model).eval()
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    h, w = dims[2].dim_value, dims[3].dim_value

    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, h, SAMPLES), rng.integers(0, w, SAMPLES)
    stem = args.onnx.name.removesuffix(".onnx")
    TESTS_DATA.mkdir(parents=True, exist_ok=True)

    inputs = {"synthetic": synthetic_image(h, w)}
    root = camvid_root()
    val_pairs = camvid_pairs(root, "val")
    inputs[VAL_IMAGE] = to_chw_float(load_pair(root / "val" / VAL_IMAGE, root / "valannot" / VAL_IMAGE)[0])
    ref = {"model": args.onnx.name, "model_sha256": sha256(args.onnx), "input_hw": [h, w],
           "pixels_yx": [[int(y), int(x)] for y, x in zip(ys, xs)], "inputs": {}}
    for name, chw in inputs.items():
        with torch.no_grad():
            probs = net(torch.from_numpy(chw[None]))[0].numpy()
        labels = probs.argmax(0).astype(np.uint8)
        label_png = f"{stem}.{name.removesuffix('.png')}.labels.png"
        Image.fromarray(labels).save(TESTS_DATA / label_png)
        ref["inputs"][name] = {"labels_png": label_png,
                               "probs": probs[:, ys, xs].T.round(7).tolist()}

    pairs = [load_pair(*p) for p in val_pairs]
    cm = evaluate_onnx(args.onnx, pairs, args.threads)
    ref["val_miou_onnx"] = cm.miou()
    ref["val_iou_onnx"] = dict(zip(CAMVID_NAMES, [float(v) for v in cm.iou()]))
    out = TESTS_DATA / f"{stem}.reference.json"
    out.write_text(json.dumps(ref) + "\n")
    print(cm.report(CAMVID_NAMES))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
