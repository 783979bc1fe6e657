#!/usr/bin/env bash
# CI: the tests that need a real SocketCAN interface (pytest -m socketcan), run inside a QEMU VM with vcan0
# (this machine's kernel has no AF_CAN). Run after .ci/run has made .venv. Prints "skipped: <reason>" and
# exits 0 only where a VM cannot start here; a VM that starts and fails, fails. See tests/vm/README.md.
#
#   .ci/vm-tests.sh                    pytest -m socketcan in the VM (~1 min)
#   .ci/vm-tests.sh --systemd-bench    then also tests/vm/systemd_bench.sh: the deploy/ units under a real
#                                      systemd in the VM, on vcan0 (~4 min; needs udev, installed here)
set -euo pipefail
cd "$(dirname "$0")/.."
packages=(qemu-system-x86 busybox-static kmod cpio can-utils)
bench=0
if [ "${1:-}" = --systemd-bench ]; then
    bench=1
    packages+=(udev)  # device units (BindsTo=sys-subsystem-net-devices-vcan0.device) need udev in the guest
fi
skip() { echo "== vm-tests skipped: $*"; exit 0; }

echo "== vm-tests: pytest -m socketcan in a VM$([ "$bench" = 1 ] && echo ', then the systemd bench')"
[ -x .venv/bin/python ] || { echo "vm-tests: no .venv (run .ci/run first)" >&2; exit 2; }
missing=()
for p in "${packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ] || ! apt-cache show linux-image-amd64 >/dev/null 2>&1; then
    [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null || skip "missing ${missing[*]:-package lists} and not root with apt-get"
    apt-get update -qq >/dev/null 2>&1 || skip "apt-get update failed (no Debian mirror reachable)"
    if [ ${#missing[@]} -gt 0 ]; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null 2>&1 \
            || skip "apt-get install ${missing[*]} failed"
    fi
fi

log=$(mktemp)
trap 'rm -f "$log"' EXIT
status=0
# Only the files that hold socketcan tests: collecting the whole suite imports every module over the
# guest's 9p mounts under TCG, which took 4-5 minutes of a loaded host before the first test ran.
mapfile -t vcan_files < <(grep -rlE "pytest\.mark\.socketcan|mark\.socketcan" tests --include='test_*.py' | sort)
[ ${#vcan_files[@]} -gt 0 ] || { echo "vm-tests: no socketcan test files found" >&2; exit 2; }
python3 tests/vm/run_in_vm.py -- .venv/bin/python -m pytest -m socketcan -v -rs -p no:cacheprovider "${vcan_files[@]}" \
    2> >(tee "$log" >&2) || status=$?
wait  # for tee
if [ "$status" = 77 ] && grep -q "cannot start a VM here" "$log"; then
    skip "$(sed -n 's/^run_in_vm: cannot start a VM here: //p' "$log")"
fi
if [ "$status" = 0 ] && [ "$bench" = 1 ]; then
    echo "== vm-tests: the systemd bench (deploy/ units on vcan0)"
    # The robot unit's compiled dot kernel, built here for a generic x86-64: the VM's emulated CPU would
    # compile it for ~100 s, past TimeoutStartSec=. The bench installs it in the unit's CacheDirectory=.
    rm -rf .vm-numba-cache
    NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR="$PWD/.vm-numba-cache" .venv/bin/python -c \
        'from wmr_hil.vision.dot_measurement import warm_up; raise SystemExit(0 if warm_up() else "no compiled dot kernel")'
    python3 tests/vm/run_in_vm.py --systemd -- tests/vm/systemd_bench.sh || status=$?
fi
exit "$status"
