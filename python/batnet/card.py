"""Write a model card (`models/NAME.md`) from a training run and the ONNX evaluation.

    python -m batnet.card --run-dir RUN --onnx ../models/batnet-tiny-camvid.onnx \
        --status "training continues" [--fp32-onnx-miou 0.4123] [--compare fp16 0.4120 33.9]

Every figure in the card is read from files (the run's history and args, the checkpoint, the
reference JSON written by `batnet.reference`); `--note` adds free text.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import onnx
import torch

from .labels import CAMVID_NAMES
from .model import BatNet, count_parameters
from .reference import TESTS_DATA
from .train import config_from_dict


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", type=Path, required=True)
    ap.add_argument("--onnx", type=Path, required=True)
    ap.add_argument("--status", required=True, help="where training stands, one sentence")
    ap.add_argument("--fp32-onnx-miou", type=float, default=None,
                    help="val mIoU of the same weights exported in fp32 (to report the fp16 effect)")
    ap.add_argument("--compare", nargs=3, action="append", default=[], metavar=("WEIGHTS", "MIOU", "MIB"),
                    help="val mIoU (ONNX Runtime) and file size of the same weights exported in another "
                         "format, e.g. fp16 0.4120 33.9")
    ap.add_argument("--torch-miou", type=float, default=None,
                    help="val mIoU of the checkpoint measured with `batnet.evaluate --checkpoint` "
                         "(default: the figure training recorded for it)")
    ap.add_argument("--hardware", default=None, help="how it was trained (threads, nice, other load)")
    ap.add_argument("--which-weights", default="the best val mIoU so far",
                    help="why these weights were shipped (CamVid card)")
    ap.add_argument("--note", action="append", default=[])
    args = ap.parse_args(argv)

    stem = args.onnx.name.removesuffix(".onnx")
    ref = json.loads((TESTS_DATA / f"{stem}.reference.json").read_text())
    best = torch.load(args.run_dir / "best.pt", map_location="cpu", weights_only=False)
    run_args = json.loads((args.run_dir / "args.json").read_text())
    history = [json.loads(l) for l in (args.run_dir / "history.jsonl").read_text().splitlines() if l.strip()]
    last = history[-1]
    cfg = config_from_dict(best["config"])
    params = count_parameters(BatNet(cfg))
    meta = {p.key: p.value for p in onnx.load(str(args.onnx)).metadata_props}
    h, w = ref["input_hw"]
    size_mb = args.onnx.stat().st_size / 2**20

    if ref.get("dataset") == "sim":
        out = args.onnx.with_suffix(".md")
        out.write_text(sim_card(args, stem, ref, best, run_args, history, cfg, params, meta, size_mb))
        print(f"wrote {out}")
        return
    per_class = "\n".join(
        f"| {name} | {100 * ref['val_iou_onnx'][name]:.1f} |" for name in CAMVID_NAMES
    )
    weights = meta.get("chiro.weights", "?")
    fp = ""
    if args.fp32_onnx_miou is not None:
        fp = (f"\nThe same weights exported with fp32 weights score {100 * args.fp32_onnx_miou:.2f} % "
              f"({weights} minus fp32: {100 * (ref['val_miou_onnx'] - args.fp32_onnx_miou):+.2f} points).")
    for fmt, miou, mib in args.compare:
        fp += (f"\nThe same weights exported with {fmt} weights ({float(mib):.1f} MiB) score "
               f"{100 * float(miou):.2f} % val mIoU with ONNX Runtime ({weights} minus {fmt}: "
               f"{100 * (ref['val_miou_onnx'] - float(miou)):+.2f} points).")
    notes = "\n".join(f"- {n}" for n in args.note)
    tiny = run_args.get("model") == "batnet-tiny"
    title, paper_m = ("BatNet-tiny", 4.9) if tiny else ("BatNet", 17.1)
    pt = args.onnx.with_suffix(".pt")
    pt_text = f", PyTorch weights `{pt.name}`" if pt.exists() else ", no PyTorch weights in the repository (size)"
    hardware = args.hardware or f"{os.cpu_count()} cores shared with other jobs, 2 torch threads at nice 19"
    torch_miou = best["val_miou"] if args.torch_miou is None else args.torch_miou
    torch_how = ("`batnet.evaluate --checkpoint`, fp32" if args.torch_miou is not None
                 else "PyTorch, fp32, recorded by training")
    evals = [r for r in history if "val_miou" in r]
    curve = ", ".join(f"{r['epoch']}: {100 * r['val_miou']:.1f}" for r in evals)
    curve = (f"Val mIoU by epoch (PyTorch, this run): {curve}." if evals
             else "No val evaluation during training yet (every few epochs; see the run's history).")
    ema_evals = [r for r in history if "ema_val_miou" in r]
    if ema_evals:
        curve += (" With the moving average of the weights (`train --ema "
                  f"{run_args.get('ema')}`): "
                  + ", ".join(f"{r['epoch']}: {100 * r['ema_val_miou']:.1f}" for r in ema_evals) + ".")
    which = args.which_weights
    if best.get("ema") is not None:
        which += (f"; the exponential moving average of the weights, decay {best['ema']} per iteration, "
                  "BatchNorm buffers included")
    goal = ("Goal (issue 6): at least 60 % val mIoU from scratch. The paper reports 77.9 % on CamVid test\n"
            "with its own training at 960×720 (train+val, GPU); DDRNet-23-slim 74.4 % with ImageNet\n"
            "pretraining." if tiny else
            "Issue 6 asks for the full BatNet trained as far as time and hardware allow. The paper reports\n"
            "80.2 % on CamVid test with its own training at 960×720 (train+val, GPU; BatNet-tiny 77.9 %).")
    holds = ("val mIoU holds" if "ci_val_images" not in ref else
             f"the mIoU of the first {ref['ci_val_images']} val images holds "
             f"({100 * ref['ci_val_miou_onnx']:.2f} %; all of val is too slow for CI)")
    text = f"""# {stem}

{title} (paper "Perceiving like a Bat", section 4, Table 1) trained from scratch on
CamVid. {args.status}

| | |
|---|---|
| file | `{args.onnx.name}` ({size_mb:.1f} MiB, {weights} weights, fp32 compute), label map `{stem}.labels.json`{pt_text} |
| architecture | `{run_args.get('model')}`, ablation `{run_args.get('ablation')}`, {params / 1e6:.2f} M parameters (paper: {paper_m} M) |
| input | `image` float32 [batch, 3, {h}, {w}], RGB in [0, 1] (normalization inside); output `probs` [batch, 11, {h}, {w}] softmax |
| data | `../shared/data/camvid` train (367 images, 480×360 as shipped there) for training, val (101) for the figures below; the paper's test split is not available here |
| recipe | AdamW lr {run_args.get('lr')} weight decay {run_args.get('weight_decay')}, poly power {run_args.get('poly_power')}, batch {run_args.get('batch')}, random scale {{0.5, 0.75, 1, 1.25, 1.5}} of 360×480, crop {run_args.get('crop')}, color jitter 0.4, horizontal flip; cross-entropy ignoring void (11) + 0.4 × auxiliary head |
| weights shipped | epoch {best['epoch']} of a {run_args.get('epochs')}-epoch schedule ({which}) |
| training so far | {last['epoch']} epoch{'' if last['epoch'] == 1 else 's'}, {last['train_seconds'] / 60:.0f} min of training wall time |
| hardware | CPU only: {cpu_name()}, {hardware} |
| val mIoU ({torch_how}, the shipped epoch) | {100 * torch_miou:.2f} % |
| val mIoU (ONNX Runtime, this file) | {100 * ref['val_miou_onnx']:.2f} % |
{fp}

{curve}

Per-class IoU on CamVid val (ONNX Runtime, this file):

| class | IoU % |
|---|---|
{per_class}

Checks (`python/tests/test_shipped_models.py`, `crates/segnet/tests/segnet.rs`): ONNX Runtime
and chiro-segnet match PyTorch (the file's weights) to 1e-4 in probability on a synthetic
image and on val image `{next(k for k in ref['inputs'] if k != 'synthetic')}`; {holds}.

{goal}
{notes}
"""
    out = args.onnx.with_suffix(".md")
    out.write_text(text)
    print(f"wrote {out}")


def sim_card(args, stem, ref, best, run_args, history, cfg, params, meta, size_mb) -> str:
    last = history[-1]
    h, w = ref["input_hw"]
    iou = ref["val_iou_onnx"]
    per_class = "\n".join(
        f"| {name} | {'absent (not in the held-out flight, never predicted)' if v is None else f'{100 * v:.1f}'} |"
        for name, v in iou.items())
    evals = [r for r in history if "val_miou" in r]
    curve = ", ".join(f"epoch {r['epoch']}: {100 * r['val_miou']:.1f}" for r in evals)
    notes = "\n".join(f"- {n}" for n in args.note)
    fp = ""
    if args.fp32_onnx_miou is not None:
        fp = (f"\nThe same weights exported with fp32 weights score {100 * args.fp32_onnx_miou:.2f} % "
              f"(fp16 minus fp32: {100 * (ref['val_miou_onnx'] - args.fp32_onnx_miou):+.2f} points).")
    return f"""# {stem}

BatNet-tiny (paper "Perceiving like a Bat", section 4, Table 1) trained from scratch on
chiro-sim images, for `chiro demo`. {args.status}

| | |
|---|---|
| file | `{args.onnx.name}` ({size_mb:.1f} MiB, {meta.get('chiro.weights', '?')} weights, fp32 compute), label map `{stem}.labels.json` (the simulator's own `label_map.json`: {cfg.num_classes} classes, no ignore id) |
| architecture | `{run_args.get('model')}`, ablation `{run_args.get('ablation')}`, {params / 1e6:.2f} M parameters (paper: 4.9 M) |
| input | `image` float32 [batch, 3, {h}, {w}] (W×H = {w}×{h}, `chiro demo`'s default camera, so no resize), RGB in [0, 1] (normalization inside); output `probs` [batch, {cfg.num_classes}, {h}, {w}] softmax |
| data | `chiro sim --images` at {w}×{h} (`python -m batnet.simdata`): train = outdoor-to-indoor seeds 1–4, apartment seeds 1–2, two-story-office seeds 1–2, 30 s each, every 3rd 10 Hz frame ({run_args.get('data')}: 808 frames); val = outdoor-to-indoor seed 0, 40 s, every 4th frame ({ref.get('val_frames', '?')} frames) — exactly `chiro demo`'s default flight, never trained on |
| recipe | the paper's: AdamW lr {run_args.get('lr')} weight decay {run_args.get('weight_decay')}, poly power {run_args.get('poly_power')}, batch {run_args.get('batch')}, random scale {{0.5, 0.75, 1, 1.25, 1.5}} of {h}×{w}, crop {run_args.get('crop')} (padding ignored), color jitter 0.4, horizontal flip; cross-entropy + 0.4 × auxiliary head |
| weights shipped | epoch {best['epoch']} of a {run_args.get('epochs')}-epoch schedule (best val mIoU) |
| training | {last['epoch']} epochs, {last['train_seconds'] / 60:.0f} min of training wall time |
| hardware | CPU only: {cpu_name()}, {os.cpu_count()} cores shared with other jobs (builds, another training run), 1 torch thread at nice 10; no GPU |
| val mIoU (PyTorch, fp32, at the best epoch) | {100 * best['val_miou']:.2f} % (classes present in val or predicted) |
| val mIoU (ONNX Runtime, this file) | {100 * ref['val_miou_onnx']:.2f} % |
| stored CI frames mIoU (ONNX Runtime) | {100 * ref['frames_miou_onnx']:.2f} % on the {len(ref['frames'])} held-out frames in `python/tests/data/{ref['frames_dir']}/` |
{fp}

Val mIoU by epoch (PyTorch): {curve}.

Per-class IoU on the held-out flight (ONNX Runtime, this file):

| class | IoU % |
|---|---|
{per_class}

Checks (`python/tests/test_shipped_models.py`, `crates/segnet/tests/segnet.rs`): ONNX Runtime
and chiro-segnet match PyTorch (the file's weights) to 1e-4 in probability on a synthetic
image and on held-out frame `{next(k for k in ref['inputs'] if k != 'synthetic')}`; the stored frames' mIoU holds.
{notes}
"""


if __name__ == "__main__":
    main()
