"""Train BatNet on CamVid (or chiro-sim exports, `--data-format sim`) with the paper's recipe (section 6.1.1): AdamW, lr 1e-3, weight
decay 0.05, poly schedule with power 0.9, random scale {0.5 .. 1.5}, random crop, color
jitter, horizontal flip. Cross-entropy ignoring the void label (11); an auxiliary head on the
segment-3 high branch weighted 0.4 (training only).

Resumable: `RUN_DIR/last.pt` holds model, optimizer, schedule position and RNG state and is
rewritten atomically after every epoch; running the same command again continues from it.
`RUN_DIR/best.pt` keeps the weights with the best val mIoU. CPU by default, CUDA when present.

    nice -n 19 python -m batnet.train --run-dir ../.venv-train/runs/tiny --threads 2 \
        >> ../.venv-train/runs/tiny.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .data import augment, load_pair, open_source, to_chw_float
from .evaluate import evaluate_torch
from .model import BatNet, BatNetConfig, count_parameters, make_config

AUX_WEIGHT = 0.4


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="batnet-tiny")
    ap.add_argument("--ablation", default=None, help="a Table 2 row, see model.ABLATIONS")
    ap.add_argument("--data", type=Path, default=None,
                    help="CamVid folder (default: shared data), or for sim a folder with train/ and val/ "
                         "holding `chiro sim --images` exports")
    ap.add_argument("--data-format", default="camvid", choices=("camvid", "sim"))
    ap.add_argument("--run-dir", type=Path, required=True)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--base-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                    help="image size that scale 1.0 means (default: the data set's: 360 480 for CamVid)")
    ap.add_argument("--crop", type=int, nargs=2, default=(288, 384), metavar=("H", "W"))
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--poly-power", type=float, default=0.9)
    ap.add_argument("--eval-every", type=int, default=2, help="epochs between val evaluations")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", type=Path, default=None,
                    help="start from these weights (a checkpoint or a state dict), fresh optimizer")
    ap.add_argument("--ema", type=float, default=None, metavar="DECAY",
                    help="also keep an exponential moving average of the weights (e.g. 0.995 per "
                         "iteration, buffers included); each evaluation scores both and best.pt keeps "
                         "whichever is better")
    ap.add_argument("--stop-after-min", type=float, default=None,
                    help="save and exit after this many minutes (resume later)")
    return ap.parse_args(argv)


def poly_lr(base: float, it: int, total: int, power: float) -> float:
    return base * (1.0 - min(it, total) / total) ** power


def save_atomic(obj, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def log(msg: str) -> None:
    print(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}", flush=True)


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if args.device == "auto" else args.device))
    args.run_dir.mkdir(parents=True, exist_ok=True)
    source = open_source(args.data_format, args.data)
    if args.base_size is None:
        args.base_size = source.base_hw

    cfg = make_config(args.model, args.ablation, num_classes=source.num_classes)
    model = BatNet(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    ema = None
    if args.ema is not None:
        if not 0.0 < args.ema < 1.0:
            raise SystemExit(f"--ema {args.ema}: the decay must lie in (0, 1)")
        ema = torch.optim.swa_utils.AveragedModel(
            model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(args.ema), use_buffers=True)

    train = [load_pair(*p) for p in source.pairs("train")]
    val = [load_pair(*p) for p in source.pairs("val")]
    iters_per_epoch = len(train) // args.batch
    total_iters = iters_per_epoch * args.epochs

    state = {"epoch": 0, "iter": 0, "best_miou": -1.0, "train_seconds": 0.0}
    last = args.run_dir / "last.pt"
    if last.exists():
        ck = torch.load(last, map_location=device, weights_only=False)
        if ck["config"] != asdict(cfg):
            raise SystemExit(f"{last} was made with another model; use a new --run-dir")
        if ck["total_iters"] != total_iters:
            # Lengthening or shortening a running schedule: the poly decay continues from
            # the current iteration towards the new end (the rate jumps once).
            log(f"schedule changed from {ck['total_iters']} to {total_iters} iterations")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if ema is not None:
            if "ema" in ck:
                ema.load_state_dict(ck["ema"])
            else:
                ema = torch.optim.swa_utils.AveragedModel(
                    model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(args.ema), use_buffers=True)
        state = ck["state"]
        rng = np.random.default_rng()
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed from {last}: epoch {state['epoch']}, iter {state['iter']}")
    else:
        rng = np.random.default_rng(args.seed)
        torch.manual_seed(args.seed)
        if args.init is not None:
            ck = torch.load(args.init, map_location=device, weights_only=False)
            weights = {k: v.float() if v.is_floating_point() else v for k, v in ck.get("model", ck).items()}
            model.load_state_dict(weights)
            if ema is not None:
                ema = torch.optim.swa_utils.AveragedModel(
                    model, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(args.ema), use_buffers=True)
            log(f"initialised from {args.init}")

    log(f"{args.model} ablation={args.ablation} params={count_parameters(model) / 1e6:.2f} M "
        f"device={device} threads={torch.get_num_threads()} train={len(train)} val={len(val)} "
        f"crop={tuple(args.crop)} batch={args.batch} epochs={args.epochs} iters={total_iters}")
    with open(args.run_dir / "args.json", "w") as f:
        json.dump({k: str(v) for k, v in vars(args).items()} | {"config": asdict(cfg)}, f, indent=2)

    t_start = time.time()
    while state["epoch"] < args.epochs:
        model.train()
        t0 = time.time()
        order = rng.permutation(len(train))
        losses = []
        for b in range(iters_per_epoch):
            idx = order[b * args.batch:(b + 1) * args.batch]
            samples = [augment(*train[i], tuple(args.crop), tuple(args.base_size), rng, source.ignore_id)
                       for i in idx]
            x = torch.from_numpy(np.stack([to_chw_float(s[0]) for s in samples])).to(device)
            y = torch.from_numpy(np.stack([s[1] for s in samples]).astype(np.int64)).to(device)
            lr = poly_lr(args.lr, state["iter"], total_iters, args.poly_power)
            for g in opt.param_groups:
                g["lr"] = lr
            logits, aux = model(x, with_aux=True)
            loss = F.cross_entropy(logits, y, ignore_index=source.ignore_id)
            loss = loss + AUX_WEIGHT * F.cross_entropy(aux, y, ignore_index=source.ignore_id)
            if not math.isfinite(loss.item()):
                raise SystemExit(f"loss became {loss.item()} at iter {state['iter']}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if ema is not None:
                ema.update_parameters(model)
            state["iter"] += 1
        state["epoch"] += 1
        state["train_seconds"] += time.time() - t0
        msg = (f"epoch {state['epoch']}/{args.epochs} loss {np.mean(losses):.4f} lr {lr:.2e} "
               f"{time.time() - t0:.0f} s (train total {state['train_seconds'] / 60:.1f} min)")
        record = {"epoch": state["epoch"], "iter": state["iter"], "loss": float(np.mean(losses)),
                  "train_seconds": state["train_seconds"]}
        if state["epoch"] % args.eval_every == 0 or state["epoch"] == args.epochs:
            candidates = [("", model)] + ([("ema ", ema.module)] if ema is not None else [])
            for tag, net in candidates:
                cm = evaluate_torch(net, val, device, num_classes=source.num_classes, ignore_id=source.ignore_id)
                miou = cm.miou()
                key = "val_miou" if not tag else "ema_val_miou"
                record |= {key: miou, key.replace("miou", "iou"): [float(v) for v in cm.iou()]}
                msg += f" | {tag}val mIoU {100 * miou:.2f}"
                if miou > state["best_miou"]:
                    state["best_miou"] = miou
                    save_atomic({"model": net.state_dict(), "config": asdict(cfg), "epoch": state["epoch"],
                                 "val_miou": miou, "train_seconds": state["train_seconds"],
                                 "ema": args.ema if tag else None},
                                args.run_dir / "best.pt")
                    msg += " (best)"
                log(f"{tag}{cm.report(source.names)}")
        log(msg)
        with open(args.run_dir / "history.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        save_atomic({"model": model.state_dict(), "optimizer": opt.state_dict(), "state": state,
                     "config": asdict(cfg), "total_iters": total_iters, "rng": rng.bit_generator.state,
                     "torch_rng": torch.get_rng_state()}
                    | ({"ema": ema.state_dict()} if ema is not None else {}), last)
        if args.stop_after_min is not None and (time.time() - t_start) / 60 > args.stop_after_min:
            log(f"stopping after {args.stop_after_min} min as asked; rerun the command to resume")
            return
    log(f"done: best val mIoU {100 * state['best_miou']:.2f}")


def config_from_dict(d: dict) -> BatNetConfig:
    d = dict(d)
    d["channels"] = tuple(tuple(c) if isinstance(c, list) else c for c in d["channels"])
    d["blocks"] = tuple(d["blocks"])
    return BatNetConfig(**d)


if __name__ == "__main__":
    main()
