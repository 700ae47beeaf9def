#!/usr/bin/env bash
# Run the kernel tests against each Warp version in the range pyproject.toml states.
#
#   experiments/check_warp_versions.sh [VERSION ...]     (default: the versions below)
#
# Each version is pip-installed (no dependencies) into a throwaway folder that goes first on
# PYTHONPATH, with its own kernel cache, on top of the active environment (torch, numpy, the
# project): a few minutes a version on 2 cores. Prints one line per version and exits 1 when any
# fails. Last run: see docs/rasteriser.md "Dependencies".
set -uo pipefail
cd "$(dirname "$0")/.."
versions=("$@")
[ ${#versions[@]} -eq 0 ] && versions=(1.19.0 1.20.1)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
status=0
for v in "${versions[@]}"; do
    dir="$tmp/warp-$v"
    if ! python -m pip install -q --no-deps --target "$dir" "warp-lang==$v"; then
        echo "warp-lang $v: install failed"; status=1; continue
    fi
    for native in 0 1; do
        if PYTHONPATH="$dir:$PWD" NMR6D_WARP_CACHE="$tmp/cache-$v" NMR6D_NO_NATIVE=$native \
            python -m pytest -p no:cacheprovider tests/test_kernels.py \
            tests/test_cuda_compile.py tests/test_raster_safety.py > "$tmp/log-$v-$native" 2>&1; then
            echo "warp-lang $v (NMR6D_NO_NATIVE=$native): pass ($(tail -1 "$tmp/log-$v-$native"))"
        else
            echo "warp-lang $v (NMR6D_NO_NATIVE=$native): FAIL"; tail -20 "$tmp/log-$v-$native"
            status=1
        fi
    done
done
exit $status
