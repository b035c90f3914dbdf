#!/usr/bin/env bash
# chiro fuse against Open3D 0.20's VoxelBlockGrid (CPU, 2 OpenMP threads) on the same 7-Scenes
# frames with the same voxel size, truncation and depth range, one after the other in one run,
# each under /usr/bin/time -v (wall, CPU, peak resident memory).
#
# usage: scripts/fuse-vs-open3d.sh [CHIRO_BIN] [FRAMES_DIR] [VOXEL_M] [TRUNC_M] [MAX_DEPTH_M] [EXTRA chiro fuse ARGS...]
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
chiro="${1:-$repo/target/release/chiro}"
frames="${2:-$repo/../shared/data/rgbd-7scenes}"
voxel="${3:-0.02}"
trunc="${4:-0.08}"
depth="${5:-4.0}"
shift $(( $# < 5 ? $# : 5 ))
python="${PYTHON:-$repo/.venv/bin/python}"
out="$(mktemp -d)"
echo "machine: $(uname -m), $(nproc) cores; load average before: $(cut -d' ' -f1-3 /proc/loadavg)"
summary() { grep -E "Elapsed|User time|System time|Maximum resident" "$1" | sed 's/^\s*/    /'; }
echo "== chiro fuse $* =="
/usr/bin/time -v "$chiro" fuse "$frames" --voxel-size "$voxel" --truncation "$trunc" --max-depth "$depth" \
    --output "$out/chiro.ply" "$@" 2> "$out/chiro.time" | tail -2
summary "$out/chiro.time"
echo "== Open3D 0.20 VoxelBlockGrid (OMP_NUM_THREADS=2) =="
OMP_NUM_THREADS=2 /usr/bin/time -v "$python" "$repo/scripts/open3d_fuse.py" "$frames" "$voxel" "$trunc" "$depth" \
    --output "$out/open3d.ply" 2> "$out/open3d.time"
summary "$out/open3d.time"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg); meshes in $out"
