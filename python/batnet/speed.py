"""Inference speed of BatNet with ONNX Runtime (CPU): Table 2's FPS column (the five ablation
rows of BatNet-tiny at 512 x 512) and Tables 3-4's (BatNet and BatNet-tiny at 480 x 360 and
960 x 720), as milliseconds per image, FPS and ratios against a baseline row of the same run.

Speed does not depend on the weights, so the models are exported with random weights
(fp32, batch norms folded as in `export`):

    # needs torch (.venv-train):
    python -m batnet.speed export --out ../target/batnet-speed
    # torch-free (the project .venv has onnxruntime):
    nice -n 10 python -m batnet.speed time --dir ../target/batnet-speed --threads 1 2 --json speed.json
    # onnxruntime's `run` alone on a shipped model (peer of the Rust bench benches/segnet.rs):
    nice -n 10 python -m batnet.speed run --model ../models/batnet-tiny-camvid.onnx --threads 1 2

`time` runs each model `--warmup` times, then `--runs` times, and reports the median.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

# (file stem, model, ablation, H, W)
TABLE2 = [(f"tiny-{a}-512", "batnet-tiny", a, 512, 512) for a in ("sa", "mhea", "nla", "nla-dra-fcffn", "nla-dra")]
TABLES34 = [
    (f"{m}-{h}x{w}".replace("batnet-", "").replace("batnet", "full"), m, None, h, w)
    for m in ("batnet-tiny", "batnet")
    for h, w in ((360, 480), (720, 960))
]
MODELS = TABLE2 + TABLES34


def export_all(out: Path, only: list[str] | None) -> None:
    import torch

    from .export import export, fold_batchnorms
    from .model import BatNet, count_parameters, make_config

    torch.manual_seed(0)
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    for stem, name, ablation, h, w in MODELS:
        if only and stem not in only:
            continue
        model = BatNet(make_config(name, ablation, aux_head=False)).eval()
        params = count_parameters(model)
        fold_batchnorms(model)
        path = out / f"{stem}.onnx"
        export(model, path, (h, w), False, {"chiro.speed_model": f"{name} ablation={ablation} random weights"})
        (out / f"{stem}.json").write_text(json.dumps(
            {"model": name, "ablation": ablation, "hw": [h, w], "params": params}) + "\n")
        print(f"wrote {path} ({params / 1e6:.2f} M parameters)", flush=True)


def session(path: Path, threads: int, fold_qdq: bool = True):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    if fold_qdq:
        # As chiro-segnet loads models: constant DequantizeLinear (int8 weights) folded at load.
        opts.add_session_config_entry("session.disable_quant_qdq", "1")
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def time_sessions(sessions: list, warmup: int, runs: int) -> list[list[float]]:
    """Times `run` of each session on the same random image, the sessions in turn for each
    of `runs` rounds (so that load changes hit all of them alike)."""
    inputs = []
    for sess in sessions:
        inp = sess.get_inputs()[0]
        x = np.random.default_rng(0).random((1, 3, inp.shape[2], inp.shape[3]), dtype=np.float32)
        inputs.append({inp.name: x})
        for _ in range(warmup):
            sess.run(None, inputs[-1])
    times = [[] for _ in sessions]
    for _ in range(runs):
        for sess, feed, ts in zip(sessions, inputs, times):
            t0 = time.perf_counter()
            sess.run(None, feed)
            ts.append(time.perf_counter() - t0)
    return times


def time_model(path: Path, threads: int, warmup: int, runs: int) -> list[float]:
    return time_sessions([session(path, threads)], warmup, runs)[0]


def time_all(directory: Path, threads: list[int], warmup: int, runs: int, only: list[str] | None) -> dict:
    import onnxruntime as ort

    results = {"onnxruntime": ort.__version__, "machine": platform.machine(), "cpus": os.cpu_count(),
               "warmup": warmup, "runs": runs, "rows": []}
    for stem, name, ablation, h, w in MODELS:
        if only and stem not in only:
            continue
        path = directory / f"{stem}.onnx"
        if not path.exists():
            raise SystemExit(f"{path} missing: run `python -m batnet.speed export --out {directory}` first")
        info = json.loads((directory / f"{stem}.json").read_text())
        for t in threads:
            ts = time_model(path, t, warmup, runs)
            med = statistics.median(ts)
            row = {"stem": stem, "model": name, "ablation": ablation, "hw": [h, w], "threads": t,
                   "params": info["params"], "median_ms": 1e3 * med, "min_ms": 1e3 * min(ts),
                   "max_ms": 1e3 * max(ts), "fps": 1.0 / med}
            results["rows"].append(row)
            print(f"{stem:28s} threads {t}: median {1e3 * med:8.1f} ms  (min {1e3 * min(ts):.1f}, "
                  f"max {1e3 * max(ts):.1f})  {1 / med:6.2f} FPS", flush=True)
    return results


def markdown(results: dict) -> str:
    rows = results["rows"]
    lines = []
    threads = sorted({r["threads"] for r in rows})

    def find(stem, t):
        return next((r for r in rows if r["stem"] == stem and r["threads"] == t), None)

    t2 = [s for s, *_ in TABLE2 if any(r["stem"] == s for r in rows)]
    if t2:
        lines += ["| Table 2 row (BatNet-tiny, 512×512) | params M | " +
                  " | ".join(f"{t} thr ms | {t} thr FPS | {t} thr FPS ÷ nla-dra" for t in threads) + " |",
                  "|---|---|" + "---|---|---|" * len(threads)]
        for s in t2:
            cells = []
            for t in threads:
                r, base = find(s, t), find("tiny-nla-dra-512", t)
                ratio = f"{r['fps'] / base['fps']:.2f}" if base else "–"
                cells.append(f"{r['median_ms']:.0f} | {r['fps']:.2f} | {ratio}")
            lines.append(f"| {find(s, threads[0])['ablation']} | {find(s, threads[0])['params'] / 1e6:.2f} | "
                         + " | ".join(cells) + " |")
        lines.append("")
    t34 = [s for s, *_ in TABLES34 if any(r["stem"] == s for r in rows)]
    if t34:
        lines += ["| Tables 3–4 model | input W×H | params M | " +
                  " | ".join(f"{t} thr ms | {t} thr FPS" for t in threads) + " |",
                  "|---|---|---|" + "---|---|" * len(threads)]
        for s in t34:
            r0 = find(s, threads[0])
            cells = [f"{find(s, t)['median_ms']:.0f} | {find(s, t)['fps']:.2f}" for t in threads]
            lines.append(f"| {r0['model']} | {r0['hw'][1]}×{r0['hw'][0]} | {r0['params'] / 1e6:.2f} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="export the random-weight models (needs torch)")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--only", nargs="*", default=None, help="file stems, e.g. tiny-nla-dra-512")
    t = sub.add_parser("time", help="time them with onnxruntime")
    t.add_argument("--dir", type=Path, required=True)
    t.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    t.add_argument("--warmup", type=int, default=2)
    t.add_argument("--runs", type=int, default=5)
    t.add_argument("--only", nargs="*", default=None)
    t.add_argument("--json", type=Path, default=None, help="write the figures here")
    r = sub.add_parser("run", help="onnxruntime's `run` alone on a shipped model (the Rust bench's peer)")
    r.add_argument("--model", type=Path, nargs="+", required=True,
                   help="one or more models, timed in turn round by round")
    r.add_argument("--keep-qdq", action="store_true",
                   help="also time each model without folding constant DequantizeLinear at load")
    r.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    r.add_argument("--warmup", type=int, default=3)
    r.add_argument("--runs", type=int, default=20)
    args = ap.parse_args(argv)
    if args.cmd == "run":
        for t in args.threads:
            cases = [(m, True) for m in args.model] + ([(m, False) for m in args.model] if args.keep_qdq else [])
            all_ts = time_sessions([session(m, t, fold) for m, fold in cases], args.warmup, args.runs)
            for (m, fold), ts in zip(cases, all_ts):
                how = "" if fold else " (DequantizeLinear not folded)"
                print(f"{m.name}{how} threads {t}: run median {1e3 * statistics.median(ts):.2f} ms "
                      f"(min {1e3 * min(ts):.2f}, max {1e3 * max(ts):.2f}, {args.runs} runs)", flush=True)
        return
    if args.cmd == "export":
        export_all(args.out, args.only)
    else:
        res = time_all(args.dir, args.threads, args.warmup, args.runs, args.only)
        if args.json:
            args.json.write_text(json.dumps(res, indent=1) + "\n")
        print(markdown(res))


if __name__ == "__main__":
    main()
