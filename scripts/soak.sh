#!/usr/bin/env bash
# Soak: `chiro run LOG --loop N` for DURATION_S seconds (default 600), its resident memory
# sampled every PERIOD_S (default 10) seconds from /proc (VmRSS and its parts: anonymous memory,
# which is the heap and thread stacks, file-backed pages and shared memory); prints every sample
# and then the first, last and largest RSS. Not part of the test suite (it takes ten minutes).
# Where the heap goes is tests/soak_heap.rs's business (a counting allocator, lock-step passes).
#
#   scripts/soak.sh LOG.mcap [DURATION_S] [PERIOD_S]
#   CHIRO=target/release/chiro CONFIG=my.toml PACE=realtime nice -n 10 scripts/soak.sh sim.mcap
#
# The loop count is large enough that the run is still going when the time is up; it is then
# stopped with SIGTERM (which finishes the output log) and the output is checked with
# `chiro info`. OUT (default a temporary file) is removed afterwards unless KEEP_OUT=1.
set -euo pipefail
log=${1:?usage: scripts/soak.sh LOG.mcap [DURATION_S] [PERIOD_S]}
duration_s=${2:-600}
period_s=${3:-10}
chiro=${CHIRO:-target/debug/chiro}
out=${OUT:-$(mktemp --suffix=.mcap)}
args=(run "$log" -o "$out" --pace "${PACE:-fast}" --loop 1000000)
[ -n "${CONFIG:-}" ] && args+=(-c "$CONFIG")
"$chiro" "${args[@]}" > /tmp/soak-run.$$.log 2>&1 &
pid=$!
trap 'kill -TERM $pid 2>/dev/null || true' EXIT
rss_kb() { awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || echo 0; }
parts_kb() { awk '/^(RssAnon|RssFile|RssShmem):/ {printf " %s", $2}' "/proc/$pid/status" 2>/dev/null; }
first=""; last=0; max=0; t=0
echo "t_s rss_kb anon_kb file_kb shmem_kb"
while [ "$t" -le "$duration_s" ]; do
  if ! kill -0 "$pid" 2>/dev/null; then
    echo "chiro run ended early:"; cat /tmp/soak-run.$$.log; exit 1
  fi
  r=$(rss_kb)
  [ -z "$first" ] && first=$r
  last=$r
  [ "$r" -gt "$max" ] && max=$r
  echo "$t $r$(parts_kb)"
  [ "$t" -ge "$duration_s" ] && break
  sleep "$period_s"
  t=$((t + period_s))
done
kill -TERM "$pid"
wait "$pid" || true
trap - EXIT
tail -n 6 /tmp/soak-run.$$.log
rm -f /tmp/soak-run.$$.log
msgs=$("$chiro" info "$out" | awk '/^messages:/ {print $2}')
printf 'RSS start %.1f MB, end %.1f MB, max %.1f MB over %d s; output %s messages (readable after SIGTERM)\n' \
  "$(echo "$first/1024" | bc -l)" "$(echo "$last/1024" | bc -l)" "$(echo "$max/1024" | bc -l)" "$duration_s" "$msgs"
[ "${KEEP_OUT:-0}" = 1 ] || rm -f "$out"
