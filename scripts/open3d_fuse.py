"""Open3D 0.20 VoxelBlockGrid (CPU) fusing a 7-Scenes folder, the baseline `chiro fuse` is timed
against (scripts/fuse-vs-open3d.sh runs both side by side).

usage: open3d_fuse.py FRAMES_DIR VOXEL_M TRUNC_M MAX_DEPTH_M [--max-frames N] [--step K]
                      [--output mesh.ply]
Reads frame-N.{depth.png,color.jpg,pose.txt} in sorted order (every K-th), integrates them as the
issue's anchor does (compute_unique_block_coordinates + integrate), extracts the mesh, writes it.
Prints one JSON line: frames, integration ms/frame (wall and CPU), end-to-end seconds, triangles.
"""
import argparse
import glob
import json
import os
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("frames")
    ap.add_argument("voxel", type=float)
    ap.add_argument("trunc", type=float)
    ap.add_argument("max_depth", type=float)
    ap.add_argument("--max-frames", type=int, default=0)
    ap.add_argument("--step", type=int, default=1)
    ap.add_argument("--output", default="")
    ap.add_argument("--no-color", action="store_true")
    a = ap.parse_args()
    t_start = time.perf_counter()
    stems = sorted(os.path.basename(p)[len("frame-"):-len(".depth.png")]
                   for p in glob.glob(f"{a.frames}/frame-*.depth.png"))[::a.step]
    if a.max_frames > 0:
        stems = stems[:a.max_frames]
    dev = o3c.Device("CPU:0")
    intrinsic = o3c.Tensor(np.loadtxt(f"{a.frames}/camera-intrinsics.txt"), o3c.Dtype.Float64)
    attrs = ("tsdf", "weight") if a.no_color else ("tsdf", "weight", "color")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=attrs,
        attr_dtypes=tuple(o3c.float32 for _ in attrs),
        attr_channels=((1), (1), (3))[: len(attrs)],
        voxel_size=a.voxel, block_resolution=8, block_count=100000, device=dev)
    mult = a.trunc / a.voxel
    wall = cpu = 0.0
    for s in stems:
        extrinsic = o3c.Tensor(np.linalg.inv(np.loadtxt(f"{a.frames}/frame-{s}.pose.txt")), o3c.Dtype.Float64)
        depth = o3d.t.io.read_image(f"{a.frames}/frame-{s}.depth.png").to(dev)
        color = None if a.no_color else o3d.t.io.read_image(f"{a.frames}/frame-{s}.color.jpg").to(dev)
        t0, c0 = time.perf_counter(), time.process_time()
        coords = vbg.compute_unique_block_coordinates(depth, intrinsic, extrinsic, depth_scale=1000.0,
                                                      depth_max=a.max_depth, trunc_voxel_multiplier=mult)
        if color is None:
            vbg.integrate(coords, depth, intrinsic, extrinsic, depth_scale=1000.0, depth_max=a.max_depth,
                          trunc_voxel_multiplier=mult)
        else:
            vbg.integrate(coords, depth, color, intrinsic, extrinsic, depth_scale=1000.0, depth_max=a.max_depth,
                          trunc_voxel_multiplier=mult)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    if a.output:
        o3d.io.write_triangle_mesh(a.output, mesh)
    print(json.dumps({
        "frames": len(stems),
        "integration_ms_per_frame_wall": 1e3 * wall / max(len(stems), 1),
        "integration_ms_per_frame_cpu": 1e3 * cpu / max(len(stems), 1),
        "end_to_end_s": time.perf_counter() - t_start,
        "triangles": len(mesh.triangles),
    }))


if __name__ == "__main__":
    main()
