#!/usr/bin/env bash
# Per-frame integration, chiro-tsdf's projective integrator against Open3D 0.20's VoxelBlockGrid
# (CPU), on the same 12 7-Scenes frames (0, 20, ..., 220; depth only), alternating the two ROUNDS
# times so both see the same machine load; prints each run's wall (and CPU) ms per frame.
# Build first: cargo build -p chiro-tsdf --release --example fuse_timing
#
# usage: scripts/tsdf-integration-vs-open3d.sh VOXEL_M THREADS [ROUNDS]
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
voxel="$1"; threads="$2"; rounds="${3:-3}"
frames="${FRAMES:-$repo/../shared/data/rgbd-7scenes}"
bin="${CARGO_TARGET_DIR:-$repo/target}/release/examples/fuse_timing"
python="${PYTHON:-$repo/.venv/bin/python}"
trunc="$(python3 -c "print(4 * $voxel)")"
echo "voxel $voxel m, truncation $trunc m, $threads threads; load average $(cut -d' ' -f1-3 /proc/loadavg)"
for _ in $(seq "$rounds"); do
    for free in band allocated; do
        VOXEL="$voxel" ONLY=projective FREE="$free" RAYON_NUM_THREADS="$threads" "$bin" "$frames" 12 | sed 's/^/chiro  /'
    done
    OMP_NUM_THREADS="$threads" "$python" "$repo/scripts/open3d_fuse.py" "$frames" "$voxel" "$trunc" 4.0 --step 10 \
        --max-frames 12 --no-color | sed 's/^/open3d /'
done
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
