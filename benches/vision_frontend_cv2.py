"""OpenCV peer timing for benches/vision_frontend.rs: the same 20 consecutive 7-Scenes frames
(ping-pong order), 640x480, 150 features: goodFeaturesToTrack (min distance 20, mask around
tracks, quality 0.01, 5x5 block) where tracks are missing, calcOpticalFlowPyrLK forward and
backward (21x21, 4 levels, 30 iterations / 0.01 px), findFundamentalMat RANSAC (1 px, 0.99).
Grey conversion and depth lookup included, JPEG decoding not. Prints ms per frame for one
OpenCV thread and for the default thread count, with the process CPU time per frame (with one
thread the counterpart of the Rust bench's pool-thread CPU time; a loaded VM inflates it far
less than wall time).

    .venv/bin/python benches/vision_frontend_cv2.py [DATA_DIR]
"""
import os
import sys
import time

import cv2
import numpy as np


def frames(data_dir):
    d = os.path.join(data_dir, "rgbd-7scenes")
    out = []
    for i in range(0, 40, 2):
        rgb = cv2.cvtColor(cv2.imread(os.path.join(d, f"frame-{i:06d}.color.jpg")), cv2.COLOR_BGR2RGB)
        depth = cv2.imread(os.path.join(d, f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        out.append((rgb, depth))
    return out


def run(seq, n_frames):
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    order = list(range(len(seq))) + list(range(len(seq) - 2, 0, -1))
    prev_gray, pts = None, np.empty((0, 1, 2), np.float32)
    tracked = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    for k in range(n_frames):
        rgb, depth = seq[order[k % len(order)]]
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if prev_gray is not None and len(pts) > 0:
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, pts, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, nxt, pts.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm((back - pts)[:, 0], axis=1) < 0.5)
            p0, p1 = pts[ok], nxt[ok]
            if len(p1) >= 8:
                _, inl = cv2.findFundamentalMat(p0, p1, cv2.FM_RANSAC, 1.0, 0.99)
                if inl is not None:
                    p1 = p1[inl[:, 0] == 1]
            pts = p1.reshape(-1, 1, 2)
            tracked += len(pts)
        missing = 150 - len(pts)
        if missing > 0:
            mask = np.full(gray.shape, 255, np.uint8)
            for p in pts[:, 0]:
                cv2.circle(mask, (int(p[0]), int(p[1])), 20, 0, -1)
            new = cv2.goodFeaturesToTrack(gray, missing, 0.01, 20, mask=mask, blockSize=5)
            if new is not None:
                pts = np.concatenate([pts, new.astype(np.float32)])
        xi = np.clip(pts[:, 0, 0].round().astype(int), 0, 639)
        yi = np.clip(pts[:, 0, 1].round().astype(int), 0, 479)
        _ = depth[yi, xi]
        prev_gray = gray
    dt = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return dt / n_frames * 1e3, tracked / max(n_frames - 1, 1), cpu / n_frames * 1e3


def main():
    data = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("CHIRO_DATA_DIR", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
    seq = frames(data)
    for threads in (1, cv2.getNumberOfCPUs()):
        cv2.setNumThreads(threads)
        run(seq, 20)
        best = min(run(seq, 200) for _ in range(3))
        print(
            f"opencv {cv2.__version__} threads={threads}: {best[0]:.2f} ms/frame, {best[1]:.1f} tracked per frame, "
            f"process CPU time {best[2]:.2f} ms/frame"
        )


if __name__ == "__main__":
    main()
