"""Write the committed reference that the torch-free CI tests check a shipped ONNX model
against: PyTorch's own output (the exported weights, BN-folded and rounded exactly as in the
file) on a synthetic input and on one CamVid val image, sampled at fixed pixels, plus the
full label image, plus the val mIoU measured with ONNX Runtime.

    python -m batnet.reference --checkpoint RUN/best.pt --onnx ../models/batnet-tiny-camvid.onnx

With `--data-format sim --data DIR` (a model trained on chiro-sim exports) the real image is
a held-out sim frame, and a few held-out frames (RGB and true labels) are copied small into
`tests/data/MODEL.frames/` with their mIoU, so that CI checks accuracy without the simulator.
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

import shutil

from .data import load_pair, open_source, synthetic_image, to_chw_float
from .evaluate import evaluate_onnx
from .export import WithSoftmax, fold_batchnorms, load_inference_model, round_weights_fp16, round_weights_int8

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
    ap.add_argument("--data-format", default="camvid", choices=("camvid", "sim"))
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=8, help="sim: held-out frames stored for CI")
    ap.add_argument("--ci-val-images", type=int, default=None,
                    help="CamVid: also record the mIoU of the first N val images, which the CI test "
                         "checks instead of all 101 (for a model too slow for the whole split in CI)")
    args = ap.parse_args(argv)
    source = open_source(args.data_format, args.data)
    torch.set_num_threads(args.threads)

    proto = onnx.load(str(args.onnx))
    meta = {p.key: p.value for p in proto.metadata_props}
    model = load_inference_model(args.checkpoint)
    fold_batchnorms(model)
    if meta.get("chiro.weights") == "fp16":
        round_weights_fp16(model)
    elif meta.get("chiro.weights") == "int8":
        round_weights_int8(model)
    net = WithSoftmax(model).eval()
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    h, w = dims[2].dim_value, dims[3].dim_value

    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, h, SAMPLES), rng.integers(0, w, SAMPLES)
    stem = args.onnx.name.removesuffix(".onnx")
    TESTS_DATA.mkdir(parents=True, exist_ok=True)

    inputs = {"synthetic": synthetic_image(h, w)}
    val_pairs = source.pairs("val")
    ref = {"model": args.onnx.name, "model_sha256": sha256(args.onnx), "input_hw": [h, w],
           "dataset": source.fmt, "pixels_yx": [[int(y), int(x)] for y, x in zip(ys, xs)], "inputs": {}}
    image_pngs = {}
    if source.fmt == "camvid":
        root = source.root
        inputs[VAL_IMAGE] = to_chw_float(load_pair(root / "val" / VAL_IMAGE, root / "valannot" / VAL_IMAGE)[0])
    else:
        # Held-out frames spread over the flight; the middle one is the real-image reference.
        frames_dir = TESTS_DATA / f"{stem}.frames"
        if frames_dir.exists():
            shutil.rmtree(frames_dir)
        frames_dir.mkdir()
        picks = [val_pairs[round(i * (len(val_pairs) - 1) / max(args.frames - 1, 1))] for i in range(args.frames)]
        frames = []
        for rgb_path, lbl_path in picks:
            name = f"{rgb_path.parents[1].name}-{rgb_path.stem}"
            shutil.copyfile(rgb_path, frames_dir / f"{name}.rgb.png")
            shutil.copyfile(lbl_path, frames_dir / f"{name}.labels.png")
            frames.append(name)
        ref["frames_dir"] = frames_dir.name
        ref["frames"] = frames
        mid = frames[len(frames) // 2]
        inputs[f"{mid}.png"] = to_chw_float(load_pair(frames_dir / f"{mid}.rgb.png", frames_dir / f"{mid}.labels.png")[0])
        image_pngs[f"{mid}.png"] = f"{frames_dir.name}/{mid}.rgb.png"
    for name, chw in inputs.items():
        with torch.no_grad():
            probs = net(torch.from_numpy(chw[None]))[0].numpy()
        labels = probs.argmax(0).astype(np.uint8)
        label_png = f"{stem}.{name.removesuffix('.png')}.labels.png"
        Image.fromarray(labels).save(TESTS_DATA / label_png)
        ref["inputs"][name] = {"labels_png": label_png,
                               "probs": probs[:, ys, xs].T.round(7).tolist()}
        if name in image_pngs:
            ref["inputs"][name]["image_png"] = image_pngs[name]

    pairs = [load_pair(*p) for p in val_pairs]
    if args.ci_val_images is not None and source.fmt == "camvid":
        n = args.ci_val_images
        head = evaluate_onnx(args.onnx, pairs[:n], args.threads, source.num_classes, source.ignore_id)
        cm = evaluate_onnx(args.onnx, pairs[n:], args.threads, source.num_classes, source.ignore_id)
        cm.mat += head.mat
        ref["ci_val_images"] = n
        ref["ci_val_miou_onnx"] = head.miou()
        print(f"first {n} val images: mIoU {100 * head.miou():.2f}")
    else:
        cm = evaluate_onnx(args.onnx, pairs, args.threads, source.num_classes, source.ignore_id)
    ref["val_miou_onnx"] = cm.miou()
    ref["val_iou_onnx"] = dict(zip(source.names, [None if np.isnan(v) else float(v) for v in cm.iou()]))
    ref["val_frames"] = len(pairs)
    if source.fmt == "sim":
        fd = TESTS_DATA / ref["frames_dir"]
        small = [load_pair(fd / f"{n}.rgb.png", fd / f"{n}.labels.png") for n in ref["frames"]]
        fcm = evaluate_onnx(args.onnx, small, args.threads, source.num_classes, source.ignore_id)
        ref["frames_miou_onnx"] = fcm.miou()
        ref["ignore_id"] = source.ignore_id
        print(f"stored frames: mIoU {100 * fcm.miou():.2f}")
    out = TESTS_DATA / f"{stem}.reference.json"
    out.write_text(json.dumps(ref) + "\n")
    print(cm.report(source.names))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
