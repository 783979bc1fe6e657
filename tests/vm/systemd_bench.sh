#!/usr/bin/env bash
# The bench under real systemd, in a VM: deploy/install.sh --bench, then the router, the base driver and the
# simulated base as their units on vcan0, with all their hardening; then the composed robot unit
# (wmr-hil-robot@vcan0: camera, servo and driver in one process) driving the simulated base. Checks that each reports READY=1, keeps
# its watchdog fed past several WatchdogSec periods without a restart, runs as the wmr-hil user, that CAN
# frames flow on vcan0, and that stopping wmr-hil.target stops them all.
#
#   python3 tests/vm/run_in_vm.py --systemd -- tests/vm/systemd_bench.sh
set -euo pipefail
if [ "${WMR_HIL_IN_VM:-}" != systemd ]; then
    echo "systemd_bench.sh installs into / and starts units: run it in the VM:" >&2
    echo "  python3 tests/vm/run_in_vm.py --systemd -- tests/vm/systemd_bench.sh" >&2
    exit 2
fi
units=(wmr-hil-router.service wmr-hil-base@vcan0.service wmr-hil-sim-base@vcan0.service)
failed=0
check() {  # check DESCRIPTION COMMAND...
    if "${@:2}"; then echo "ok:   $1"; else echo "FAIL: $1"; failed=1; fi
}
t0=$(date +%s.%N)
elapsed() { printf '%.1f s' "$(echo "$(date +%s.%N) - $t0" | bc)"; }

# The venv is the project's own (editable install), reached through the prefix the units name.
mkdir -p /opt/wmr-hil
ln -sfn "$PWD/.venv" /opt/wmr-hil/venv
deploy/install.sh --bench --no-venv
# VM-only adaptations, in the guest's throw-away overlay: this Python lives under /root (pyenv), which the
# wmr-hil user must traverse and ProtectHome= would hide. On a robot the venv's Python is /usr/bin/python3.
chmod o+x /root
# ... and the checkout's own folders must be traversable by that user (a CI clone may sit in a 0700 temp dir).
d="$PWD"
while [ "$d" != / ]; do chmod o+x "$d"; d=$(dirname "$d"); done
mkdir -p /etc/systemd/system/wmr-hil-.service.d
printf '[Service]\nProtectHome=read-only\n' > /etc/systemd/system/wmr-hil-.service.d/50-vm.conf
# A checkout under /tmp (a CI clone) holds the venv the units run: PrivateTmp= would hide it from them.
case "$PWD" in
    /tmp/*|/var/tmp/*) printf 'PrivateTmp=no\n' >> /etc/systemd/system/wmr-hil-.service.d/50-vm.conf ;;
esac
systemctl daemon-reload

echo "== starting ${units[*]} ($(elapsed))"
# Type=notify: start returns once each has sent READY=1, and fails if it exits or times out first.
check "start (READY=1 from each)" systemctl start "${units[@]}"
echo "== started ($(elapsed)); letting 3 watchdog periods pass"
sleep 6
for unit in "${units[@]}"; do
    check "$unit active" systemctl is-active --quiet "$unit"
    check "$unit not restarted" test "$(systemctl show -p NRestarts --value "$unit")" = 0
    check "$unit fed its watchdog" test "$(systemctl show -p WatchdogTimestampMonotonic --value "$unit")" -gt 0
    pid=$(systemctl show -p MainPID --value "$unit")
    check "$unit runs as wmr-hil" test "$(ps -o user= -p "$pid" 2>/dev/null)" = wmr-hil
done
check "CAN frames on vcan0" timeout 10 candump -n 5 vcan0
echo "== exposure of the units as installed"
for unit in "${units[@]}"; do
    systemd-analyze security --no-pager "$unit" | tail -1
done

# The target stops first (it is ordered after what it wants), its PartOf= services right after it.
# 30 s: TimeoutStopSec=10s kills a unit that does not stop on SIGTERM, and one slow emulated VM took
# longer than 15 s for the three at once (the state seen last is printed if it fails).
inactive_within_30s() {
    for _ in $(seq 60); do
        [ "$(systemctl is-active "$1")" = inactive ] && return 0
        sleep 0.5
    done
    echo "  $1: $(systemctl show -p ActiveState -p SubState -p NRestarts --value "$1" | tr '\n' ' ')"
    return 1
}
check "stop wmr-hil.target" systemctl stop wmr-hil.target
for unit in "${units[@]}"; do
    check "$unit stopped with the target (PartOf=)" inactive_within_30s "$unit"
    check "$unit stopped cleanly (not killed by its watchdog)" test "$(systemctl show -p Result --value "$unit")" = success
done

# The composed layout: camera, servo and driver as wmr-hil-robot@vcan0 (with the simulated camera, whose
# scene and taught image come from the demo's scenario), beside the router and the simulated base.
echo "== the composed robot ($(elapsed))"
.venv/bin/python - <<'PY'
from wmr_hil.config import dump_toml, load_toml
from wmr_hil.nodes.demo import demo_scenario_dict, write_teach_from_scenario
from wmr_hil.closed_loop.scenario import scenario_from_dict

data = demo_scenario_dict()
scenario = scenario_from_dict(data)
write_teach_from_scenario(scenario, "/var/lib/wmr-hil/teach.json")
doc = load_toml("/etc/wmr-hil/wmr-hil.toml")
cam = scenario.camera
doc["camera"] = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height}
doc["target"] = {"points": scenario.target_points.tolist()}
doc["start"] = {"x": scenario.start.x, "y": scenario.start.y, "theta": scenario.start.theta}
doc["grabber"] = {**doc["grabber"], "backend": "sim"}  # [grabber.opencv] stays, unread
doc["controller"] = dict(data["controller"])
doc["host"] = {"cpu_dma_latency_us": 0}  # the robot unit holds PM QoS (udev rule, DeviceAllow=) while it runs
open("/etc/wmr-hil/wmr-hil.toml", "w").write(dump_toml(doc))
PY
chown -R wmr-hil:wmr-hil /var/lib/wmr-hil
# The dot kernel the robot unit runs (numba), compiled on the host for a generic x86-64 by .ci/vm-tests.sh
# into the unit's CacheDirectory=: compiling it under the VM's emulation takes ~100 s, loading it ~25 s.
# (Not 50-vm.conf: a drop-in of that name here would mask the wmr-hil-.service.d one for this unit.)
robot_dropin=/etc/systemd/system/wmr-hil-robot@.service.d
mkdir -p "$robot_dropin"
if [ -d .vm-numba-cache ]; then
    kernel=1
    mkdir -p /var/cache/wmr-hil/numba
    cp -a .vm-numba-cache/. /var/cache/wmr-hil/numba/
    chown -R wmr-hil:wmr-hil /var/cache/wmr-hil
    printf '[Service]\nEnvironment=NUMBA_CPU_NAME=generic\nTimeoutStartSec=240s\n' > "$robot_dropin/60-vm-kernel.conf"
else
    kernel=0
    echo "   no .vm-numba-cache (built by .ci/vm-tests.sh): the robot measures its dots in Python (WMR_HIL_NUMBA=0)"
    printf '[Service]\nEnvironment=WMR_HIL_NUMBA=0\n' > "$robot_dropin/60-vm-kernel.conf"
fi
systemctl daemon-reload
composed=(wmr-hil-router.service wmr-hil-sim-base@vcan0.service wmr-hil-robot@vcan0.service)
# The wheel commands (0x100) from before the start: the emulated robot reaches the goal ~10-17 s after
# READY=1 and its wheels then stop, so a look taken a few checks later can miss the whole drive.
candump vcan0,100:7FF > /tmp/robot-wheels.txt 2>/dev/null &
wheels=$!
check "start the composed robot (READY=1 from each)" systemctl start "${composed[@]}"
sleep 6
robot=wmr-hil-robot@vcan0.service
check "$robot active" systemctl is-active --quiet "$robot"
check "$robot not restarted" test "$(systemctl show -p NRestarts --value "$robot")" = 0
check "$robot fed its watchdog" test "$(systemctl show -p WatchdogTimestampMonotonic --value "$robot")" -gt 0
if [ "$kernel" = 1 ]; then  # under the unit's sandbox (W^X allowed for it alone), from its cache
    check "$robot tracks its dots with the compiled kernel" \
        bash -c "journalctl -u $robot --no-pager | grep -q 'the compiled kernel is in use'"
fi
check "$robot holds the CPUs' wake-up latency (PM QoS, as wmr-hil through the udev rule)" \
    bash -c "journalctl -u $robot --no-pager | grep -q 'holding the CPUs. wake-up latency at <= 0 us'"
check "$robot's PM QoS request is in force (/dev/cpu_dma_latency reads 0)" \
    bash -c "test \"\$(od -An -td4 -N4 /dev/cpu_dma_latency | tr -d ' ')\" = 0"
check "$robot runs as wmr-hil" test "$(ps -o user= -p "$(systemctl show -p MainPID --value "$robot")")" = wmr-hil
# The servo drove the simulated base: wheel commands with a non-zero drive speed (bytes 0-1).
kill "$wheels" 2>/dev/null || true
wait "$wheels" 2>/dev/null || true
driving() { awk '$4 != "00" || $5 != "00" { found = 1 } END { exit !found }' /tmp/robot-wheels.txt; }
check "$robot drove the base (non-zero wheel commands on vcan0, $(wc -l < /tmp/robot-wheels.txt) seen)" driving
# Conflicts=: the three-process driver starting stops the composed robot (never two drivers on one base).
systemctl start wmr-hil-base@vcan0.service || true
check "starting wmr-hil-base@vcan0 stops $robot (Conflicts=)" inactive_within_30s "$robot"
check "$robot stopped cleanly (not killed by its watchdog)" test "$(systemctl show -p Result --value "$robot")" = success
check "stop wmr-hil.target (composed)" systemctl stop wmr-hil.target
echo "== what the robot answered (its journal)"
journalctl -u "$robot" --no-pager -o cat | grep -E "kernel|tracking ids|mode |latency over|DriverStats" | cut -c1-240 | tail -8
units+=("$robot")

if [ "$failed" = 1 ]; then
    systemctl status --no-pager -l "${units[@]}" || true
    for unit in "${units[@]}"; do
        echo "== journal of $unit"
        journalctl --no-pager -o short-monotonic -u "$unit" | tail -40
    done
fi
echo "== bench $([ "$failed" = 0 ] && echo passed || echo FAILED) ($(elapsed))"
exit "$failed"
