#!/bin/sh
# Run a command (the test suite) in a loopback-only network namespace where that works.
#   sh tests/isolated.sh .venv/bin/python -m pytest -q
# Inside `unshare -n` only `lo` exists (brought up here): the tests' UDP sockets, Dask's
# LocalClusters and PX4 SITL cannot reach or be reached from any network, nor collide with ports
# in use on the machine. The filesystem is shared (PX4's /tmp lock and socket included). Where
# no namespace can be made (not root, no CAP_SYS_ADMIN, no `ip`), the command runs as it is,
# after one line saying why. The command's exit status is kept (pytest's 5, "no tests", too).
set -u
[ $# -gt 0 ] || { echo "usage: $0 COMMAND [ARG...]" >&2; exit 2; }
if why=$(unshare -n sh -c 'ip link set lo up' 2>&1); then
    exec unshare -n sh -c 'ip link set lo up && exec "$@"' isolated.sh "$@"
fi
why=$(printf '%s' "${why:-unshare -n failed}" | tr '\n' ' ')
echo "tests/isolated.sh: no loopback-only network namespace (${why% }); running without it" >&2
exec "$@"
