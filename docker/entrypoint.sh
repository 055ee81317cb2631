#!/bin/sh
# The image's entry point: `meshwave "$@"`, once the codec kernels compiled into the image are
# usable. numba loads cached kernels only from a directory it can write; under a read-only root
# (compose's `read_only: true`, `docker run --read-only`) the image's cache would be ignored and
# every worker process would compile the kernels again (~20-40 s before the first job). Then
# the cache is copied to a fresh directory under $TMPDIR (a tmpfs in compose) first.
set -eu
cache=${NUMBA_CACHE_DIR:-}
if [ -n "$cache" ] && [ -d "$cache" ] && ! touch "$cache/.writable" 2>/dev/null; then
    if copy=$(mktemp -d "${TMPDIR:-/tmp}/meshwave-numba.XXXXXX" 2>/dev/null) \
        && cp -R "$cache/." "$copy/"; then
        export NUMBA_CACHE_DIR="$copy"
    else
        echo "meshwave-entrypoint: $cache is read-only and ${TMPDIR:-/tmp} is not writable:" \
             "each worker will compile the codec kernels (mount a tmpfs on /tmp)" >&2
    fi
fi
exec meshwave "$@"
