"""Cross-check chiro's UBX RXM-RAWX decoding against pyubx2 (PyPI) on the u-blox walk log.

Usage (repository root): .venv/bin/python crates/estimator/scripts/pyubx2_rawx_check.py [file.ubx]
"""

import os
import subprocess
import sys

from pyubx2 import UBXReader

DATA = os.environ.get("CHIRO_DATA_DIR", os.path.join(os.path.dirname(__file__), "../../../../shared/data"))
SYSTEMS = {0: "G", 1: "S", 2: "E", 3: "C", 5: "J", 6: "R"}


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else os.path.join(DATA, "gnss-imu-ublox-walk/gnss_1730.ubx")
    out = subprocess.run(["cargo", "run", "-q", "-p", "chiro-estimator", "--example", "ubx_dump", "--", path],
                         check=True, capture_output=True, text=True).stdout
    ours = {}
    for line in out.splitlines():
        f = line.split(",")
        if f[0] == "rawx":
            ours.setdefault((round(float(f[1]), 3), f[3], int(f[4])), []).append(f[6:11])
    theirs = 0
    matched = 0
    worst = 0.0
    counts = {}
    with open(path, "rb") as stream:
        for _, msg in UBXReader(stream, protfilter=2, quitonerror=0):
            if msg is None:
                continue
            counts[msg.identity] = counts.get(msg.identity, 0) + 1
            if msg.identity != "RXM-RAWX":
                continue
            for i in range(1, msg.numMeas + 1):
                n = f"_{i:02d}"
                sys_letter = SYSTEMS.get(getattr(msg, "gnssId" + n))
                if sys_letter is None:
                    continue
                theirs += 1
                key_prefix = (round(msg.rcvTow, 3), sys_letter, getattr(msg, "svId" + n))
                cands = ours.get(key_prefix, [])
                pr = getattr(msg, "prMes" + n)
                do = getattr(msg, "doMes" + n)
                for v in cands:
                    # chiro leaves out a pseudorange the receiver flags invalid (trkStat bit 0).
                    pr_ok = not v[0] or abs(float(v[0]) - pr) < 1e-3
                    if pr_ok and v[2] and abs(float(v[2]) - do) < 1e-3:
                        matched += 1
                        if v[0]:
                            worst = max(worst, abs(float(v[0]) - pr))
                        break
    print(f"pyubx2 message counts: {counts}")
    total = sum(len(v) for v in ours.values())
    print(f"RAWX measurements: pyubx2 {theirs}, chiro {total}, matched on (time, sat, pr, doppler) {matched},"
          f" largest pseudorange difference {worst:.2e} m")


if __name__ == "__main__":
    main()
