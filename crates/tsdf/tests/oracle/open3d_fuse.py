"""Oracle for chiro-tsdf: fuse the same 7-Scenes frames with Open3D's VoxelBlockGrid (same voxel
size, truncation and depth range) and compare its mesh with chiro's.

usage: open3d_fuse.py FRAMES_DIR CHIRO_MESH.ply VOXEL_M TRUNC_M MAX_DEPTH_M STEM [STEM ...]
prints one JSON line: two-sided vertex-to-mesh distances (m) and timings.
"""
import json
import sys
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c


def main():
    frames, chiro_ply = sys.argv[1], sys.argv[2]
    voxel, trunc, max_depth = (float(v) for v in sys.argv[3:6])
    stems = sys.argv[6:]
    dev = o3c.Device("CPU:0")
    k = np.loadtxt(f"{frames}/camera-intrinsics.txt")
    intrinsic = o3c.Tensor(k, o3c.Dtype.Float64)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=8,
        block_count=100000,
        device=dev,
    )
    mult = trunc / voxel
    t_integrate = 0.0
    for s in stems:
        pose = np.loadtxt(f"{frames}/frame-{s}.pose.txt")
        extrinsic = o3c.Tensor(np.linalg.inv(pose), o3c.Dtype.Float64)
        depth = o3d.t.io.read_image(f"{frames}/frame-{s}.depth.png").to(dev)
        color = o3d.t.io.read_image(f"{frames}/frame-{s}.color.jpg").to(dev)
        t0 = time.perf_counter()
        coords = vbg.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, depth_scale=1000.0, depth_max=max_depth, trunc_voxel_multiplier=mult
        )
        vbg.integrate(coords, depth, color, intrinsic, extrinsic, depth_scale=1000.0, depth_max=max_depth,
                      trunc_voxel_multiplier=mult)
        t_integrate += time.perf_counter() - t0
    # Open3D skips voxels with weight <= threshold: 0.5 keeps those seen once, as chiro does.
    o3d_mesh = vbg.extract_triangle_mesh(weight_threshold=0.5).to_legacy()
    chiro_mesh = o3d.io.read_triangle_mesh(chiro_ply)
    if len(chiro_mesh.triangles) == 0 or len(o3d_mesh.triangles) == 0:
        print(json.dumps({"error": "empty mesh", "chiro_triangles": len(chiro_mesh.triangles),
                          "open3d_triangles": len(o3d_mesh.triangles)}))
        return

    def distances(points_mesh, target_mesh):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(target_mesh))
        pts = o3c.Tensor(np.asarray(points_mesh.vertices, dtype=np.float32))
        return scene.compute_distance(pts).numpy()

    d_c2o = distances(chiro_mesh, o3d_mesh)
    d_o2c = distances(o3d_mesh, chiro_mesh)

    def stats(d):
        return {"mean": float(d.mean()), "median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
                "within_voxel": float((d < voxel).mean())}

    print(json.dumps({
        "frames": len(stems),
        "chiro_vertices": len(chiro_mesh.vertices), "chiro_triangles": len(chiro_mesh.triangles),
        "open3d_vertices": len(o3d_mesh.vertices), "open3d_triangles": len(o3d_mesh.triangles),
        "chiro_to_open3d": stats(d_c2o), "open3d_to_chiro": stats(d_o2c),
        "two_sided_mean_m": float((d_c2o.mean() + d_o2c.mean()) / 2.0),
        "open3d_ms_per_frame": 1e3 * t_integrate / len(stems),
    }))


if __name__ == "__main__":
    main()
