#!/usr/bin/env bash
# The dependency-layer rule of ARCHITECTURE.md: the algorithm crates and chiro-types know
# nothing of transports, log formats, the CLI or the logger subscriber. Fails, naming the
# crate and the path, if any of them reaches one of those crates (normal or build edges).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
forbidden='^(iceoryx2|mcap|clap|tracing-subscriber) v'
status=0
for crate in chiro-types chiro-estimator chiro-segnet chiro-tsdf chiro-hsg; do
    tree="$(cargo tree -p "$crate" -e normal,build --prefix none --no-dedupe --all-features)"
    if hits="$(grep -E "$forbidden" <<<"$tree" | sort -u)" && [[ -n "$hits" ]]; then
        echo "layer check: $crate depends on a forbidden crate:" >&2
        while read -r line; do
            name="${line%% *}"
            echo "  $line   (path: cargo tree -p $crate -i $name)" >&2
        done <<<"$hits"
        status=1
    fi
done
[[ $status -eq 0 ]] && echo "layer check: ok (types, estimator, segnet, tsdf, hsg are free of iceoryx2, mcap, clap, tracing-subscriber)"
exit $status
