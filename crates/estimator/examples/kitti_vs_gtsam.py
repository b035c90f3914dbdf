#!/usr/bin/env python3
"""chiro's `kitti_imu_gps` and GTSAM's `IMUKittiExampleGPS.py` back to back on the same files.

    cargo build -p chiro-estimator --release --example kitti_imu_gps
    .venv/bin/python crates/estimator/examples/kitti_vs_gtsam.py [--chiro BIN] [--runs N] [-- chiro args]

Runs each `--runs` times (default 3), alternating, and prints per run the wall time and the CPU
time (user + system of the child process) of both, their medians, the ratio GTSAM / chiro, and
both 3-D RMS errors against the GPS fixes (chiro's as it prints it, GTSAM's computed from the
result file it writes). GTSAM's example reads its own copy of the KITTI files from the wheel
(`gtsam.findExampleDataFile`), the same files as `../shared/data/imu-gps-kitti`, and runs with
iSAM2's QR factorization (the shipped Cholesky setting stops with an indeterminate-system error
on these files, as `../shared/data/README.md` records); its console
output (one print per state) goes to /dev/null, and Python's start-up and `import gtsam` are
part of its time, as they are when a user runs the example.
"""

import argparse
import math
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def timed(cmd, cwd=None, capture=True):
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=cwd, check=True, text=True,
                         stdout=subprocess.PIPE if capture else subprocess.DEVNULL,
                         stderr=subprocess.PIPE)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, out.stdout or ""


def gtsam_rms(path):
    sq, n = 0.0, 0
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            v = [float(x) for x in line.split(",")]
            sq += (v[1] - v[8]) ** 2 + (v[2] - v[9]) ** 2 + (v[3] - v[10]) ** 2
            n += 1
    return math.sqrt(sq / n), n


def main():
    repo = Path(__file__).resolve().parents[3]
    target = Path(os.environ.get("CARGO_TARGET_DIR", repo / "target"))
    p = argparse.ArgumentParser()
    p.add_argument("--chiro", default=str(target / "release" / "examples" / "kitti_imu_gps"))
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("chiro_args", nargs="*")
    a = p.parse_args()
    import gtsam  # noqa: F401  (fails early, with a clear message, when the venv lacks it)
    shipped = Path(gtsam.__file__).parent / "examples" / "IMUKittiExampleGPS.py"
    rows = {"chiro": [], "gtsam": []}
    chiro_rms = gt_rms = None
    with tempfile.TemporaryDirectory() as tmp:
        out_csv = Path(tmp) / "gtsam.csv"
        # The shipped example's iSAM2 Cholesky stops with an IndeterminateSystemException on
        # these files (x21); QR runs, as for the stored reference result.
        src = shipped.read_text(encoding="utf-8")
        marker = 'isam_params.setFactorization("CHOLESKY")'
        if marker not in src:
            sys.exit(f"{shipped}: no '{marker}' line to patch")
        src = src.replace(marker, 'isam_params.setFactorization("QR")', 1)
        example = Path(tmp) / "IMUKittiExampleGPS_qr.py"
        example.write_text(src, encoding="utf-8")
        for _ in range(a.runs):
            wall, cpu, text = timed([a.chiro, *a.chiro_args])
            m = re.search(r"3-D RMS ([0-9.]+) m", text)
            chiro_rms = float(m.group(1)) if m else float("nan")
            rows["chiro"].append((wall, cpu))
            wall, cpu, _ = timed([sys.executable, str(example), "--output_filename", str(out_csv)],
                                 cwd=tmp, capture=False)
            gt_rms, n = gtsam_rms(out_csv)
            rows["gtsam"].append((wall, cpu))
    for name in ("chiro", "gtsam"):
        for k, (w, c) in enumerate(rows[name]):
            print(f"run {k + 1} {name:5s}: wall {w:.3f} s, CPU {c:.3f} s")
    med = {k: (statistics.median(w for w, _ in v), statistics.median(c for _, c in v)) for k, v in rows.items()}
    print(f"chiro: 3-D RMS {chiro_rms:.3f} m, median wall {med['chiro'][0]:.3f} s, CPU {med['chiro'][1]:.3f} s")
    print(f"GTSAM: 3-D RMS {gt_rms:.3f} m over {n} states, median wall {med['gtsam'][0]:.3f} s, "
          f"CPU {med['gtsam'][1]:.3f} s")
    print(f"GTSAM / chiro: wall {med['gtsam'][0] / med['chiro'][0]:.2f}x, CPU {med['gtsam'][1] / med['chiro'][1]:.2f}x")
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
