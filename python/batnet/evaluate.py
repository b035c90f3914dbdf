"""Evaluate BatNet on CamVid val (void label 11 ignored) or on chiro-sim exports
(`--data-format sim --data DIR`, DIR/val/* exports; the sim has no ignore id): mIoU and
per-class IoU.

    python -m batnet.evaluate --checkpoint RUN/best.pt          # PyTorch weights
    python -m batnet.evaluate --onnx ../models/batnet-tiny-camvid.onnx
    python -m batnet.evaluate --pred-dir OUT                     # label PNGs, e.g. from
                                                                 # `chiro segment`

Images are fed at the model's input size (bilinear resize when they differ) and the
prediction is brought back to the label's size (nearest) before scoring.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from .data import camvid_pairs, camvid_root, load_pair, open_source, to_chw_float
from .labels import CAMVID_IGNORE, CAMVID_NAMES
from .metrics import ConfusionMatrix

NUM_CLASSES = len(CAMVID_NAMES)


def evaluate_torch(model, pairs, device, batch: int = 4, num_classes: int = NUM_CLASSES,
                   ignore_id: int = CAMVID_IGNORE) -> ConfusionMatrix:
    """`pairs`: loaded (rgb, label) arrays. Restores the model's training mode after."""
    import torch

    cm = ConfusionMatrix(num_classes, ignore_id)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for i in range(0, len(pairs), batch):
            chunk = pairs[i:i + batch]
            x = torch.from_numpy(np.stack([to_chw_float(r) for r, _ in chunk])).to(device)
            pred = model(x).argmax(1).cpu().numpy()
            for (_, lbl), p in zip(chunk, pred):
                cm.update(lbl, p)
    model.train(was_training)
    return cm


def evaluate_onnx(path: Path, pairs, threads: int = 2, num_classes: int = NUM_CLASSES,
                  ignore_id: int = CAMVID_IGNORE) -> ConfusionMatrix:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    # As chiro-segnet loads models: constant DequantizeLinear (int8 weights) folded at load.
    opts.add_session_config_entry("session.disable_quant_qdq", "1")
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    h, w = inp.shape[2], inp.shape[3]
    cm = ConfusionMatrix(num_classes, ignore_id)
    for rgb, lbl in pairs:
        if rgb.shape[:2] != (h, w):
            rgb = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))
        probs = sess.run(None, {inp.name: to_chw_float(rgb)[None]})[0]
        pred = probs[0].argmax(0).astype(np.uint8)
        if pred.shape != lbl.shape:
            pred = np.asarray(Image.fromarray(pred).resize(lbl.shape[::-1], Image.NEAREST))
        cm.update(lbl, pred)
    return cm


def evaluate_pred_dir(pred_dir: Path, root: Path, split: str) -> ConfusionMatrix:
    cm = ConfusionMatrix(NUM_CLASSES, CAMVID_IGNORE)
    for img, lbl_path in camvid_pairs(root, split):
        pred_path = pred_dir / img.name
        if not pred_path.exists():
            raise FileNotFoundError(f"no prediction {pred_path} for {img.name}")
        cm.update(np.asarray(Image.open(lbl_path)), np.asarray(Image.open(pred_path)))
    return cm


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path)
    src.add_argument("--onnx", type=Path)
    src.add_argument("--pred-dir", type=Path)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--data-format", default="camvid", choices=("camvid", "sim"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=None, help="only the first N images")
    args = ap.parse_args(argv)
    source = open_source(args.data_format, args.data)
    root = source.root

    if args.pred_dir is not None:
        if source.fmt != "camvid":
            raise SystemExit("--pred-dir is for CamVid (prediction PNGs named like the val images)")
        cm = evaluate_pred_dir(args.pred_dir, root, args.split)
    else:
        pairs = [load_pair(*p) for p in source.pairs(args.split)[: args.limit]]
        if args.onnx is not None:
            cm = evaluate_onnx(args.onnx, pairs, args.threads, source.num_classes, source.ignore_id)
        else:
            import torch

            from .model import BatNet
            from .train import config_from_dict

            torch.set_num_threads(args.threads)
            ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
            model = BatNet(config_from_dict(ck["config"]))
            model.load_state_dict(ck["model"])
            cm = evaluate_torch(model, pairs, torch.device("cpu"), num_classes=source.num_classes,
                                ignore_id=source.ignore_id)
    print(cm.report(source.names))


if __name__ == "__main__":
    main()
