#!/usr/bin/env bash
# Install wmr-hil as systemd services: a venv under PREFIX, the units, the CAN link set-up, a default config,
# the system user; then enable wmr-hil.target. Idempotent: run it again to upgrade. See deploy/README.md.
set -euo pipefail

usage() {
    cat <<'EOF'
usage: deploy/install.sh [options]
  --prefix DIR       where the venv goes (default /opt/wmr-hil); the units' ExecStart= follow it
  --root DIR         install into DIR as the filesystem root (an image, a test); no systemctl calls,
                     units are enabled by symlinks as `systemctl enable` would make them
  --can IFACE        the motor CAN interface (default can0): wmr-hil-base@IFACE, 80-IFACE.network
  --bench            bench without motors: vcan0 (80-vcan0.netdev), wmr-hil-base@vcan0 and
                     wmr-hil-sim-base@vcan0; a new config gets [base] can = "socketcan:vcan0"
  --composed         camera, servo and base driver as one process, wmr-hil-robot@IFACE, instead of
                     wmr-hil-camera, wmr-hil-servo and wmr-hil-base@IFACE (the shortest frame -> CAN path)
  --python PY        interpreter for the venv (default python3, >= 3.11)
  --pip-args ARGS    extra pip install arguments (e.g. "--no-index --find-links /srv/wheels")
  --no-venv          do not create or update the venv
  --no-enable        install the units but do not enable them
  --enable-networkd  also `systemctl enable --now systemd-networkd` (applies 80-*.network at boot)
  --dry-run          print what would be done, change nothing
  -h, --help
EOF
}

prefix=/opt/wmr-hil
root=/
iface=can0
bench=0
composed=0
python=python3
pip_args=""
venv=1
enable=1
networkd=0
dry=0
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) prefix=$2; shift 2 ;;
        --root) root=$2; shift 2 ;;
        --can) iface=$2; shift 2 ;;
        --bench) bench=1; iface=vcan0; shift ;;
        --composed) composed=1; shift ;;
        --python) python=$2; shift 2 ;;
        --pip-args) pip_args=$2; shift 2 ;;
        --no-venv) venv=0; shift ;;
        --no-enable) enable=0; shift ;;
        --enable-networkd) networkd=1; shift ;;
        --dry-run) dry=1; shift ;;
        -h | --help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$prefix" in /*) ;; *) echo "install.sh: --prefix must be absolute" >&2; exit 2 ;; esac
case "$iface" in *[!A-Za-z0-9_.-]* | "") echo "install.sh: bad interface name $iface" >&2; exit 2 ;; esac

deploy=$(cd "$(dirname "$0")" && pwd)
source_dir=$(dirname "$deploy")
if [ ! -d "$root" ]; then
    [ "$dry" = 1 ] || mkdir -p "$root"
fi
root=$(cd "$root" 2>/dev/null && pwd || echo "$root")
R=${root%/}                      # "" for the live system
live=0
[ -z "$R" ] && live=1
units_dir=$R/etc/systemd/system
network_dir=$R/etc/systemd/network
config_dir=$R/etc/wmr-hil
share_dir=$R$prefix/share
manifest=$share_dir/installed-files

if [ "$live" = 1 ] && [ "$dry" = 0 ] && [ "$(id -u)" != 0 ]; then
    echo "install.sh: installing into / needs root (or use --dry-run, or --root DIR)" >&2
    exit 1
fi

say() { echo "install.sh: $*"; }
# run CMD...: run it, or print it under --dry-run.
run() {
    if [ "$dry" = 1 ]; then
        printf '+'; printf ' %q' "$@"; printf '\n'
    else
        "$@"
    fi
}
installed=()
# put MODE SRC DST: install one file, with /opt/wmr-hil replaced by the prefix (units, docs).
put() {
    local mode=$1 src=$2 dst=$3
    installed+=("${dst#"$R"}")
    if [ "$dry" = 1 ]; then
        printf '+ install -D -m %s %q %q\n' "$mode" "$src" "$dst"
        return
    fi
    local tmp
    tmp=$(mktemp)
    sed "s#/opt/wmr-hil#$prefix#g" "$src" > "$tmp"
    install -D -m "$mode" "$tmp" "$dst"
    rm -f "$tmp"
}
# link NAME TARGET-UNIT-FILE WANTS-DIR: what `systemctl enable` does, for --root installs.
link() {
    run mkdir -p "$units_dir/$3"
    run ln -sfn "/etc/systemd/system/$2" "$units_dir/$3/$1"
}

if [ "$composed" = 1 ]; then
    services=(wmr-hil-router.service "wmr-hil-robot@$iface.service")
else
    services=(wmr-hil-router.service wmr-hil-camera.service wmr-hil-servo.service "wmr-hil-base@$iface.service")
fi
[ "$bench" = 1 ] && services+=("wmr-hil-sim-base@$iface.service")
say "root ${R:-/}, prefix $prefix, CAN interface $iface$([ "$bench" = 1 ] && echo ' (bench)')$([ "$dry" = 1 ] && echo ', dry run')"

# 1. The system user.
put 0644 "$deploy/sysusers.d/wmr-hil.conf" "$R/etc/sysusers.d/wmr-hil.conf"
if command -v systemd-sysusers >/dev/null; then
    if [ "$live" = 1 ]; then
        run systemd-sysusers /etc/sysusers.d/wmr-hil.conf
    else
        run systemd-sysusers --root="$R" "$R/etc/sysusers.d/wmr-hil.conf"
    fi
else
    say "warning: no systemd-sysusers: create the system user wmr-hil yourself"
fi

# 2. The venv.
if [ "$venv" = 1 ]; then
    if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        echo "install.sh: $python is missing or older than 3.11 (--python PY)" >&2
        exit 1
    fi
    if [ -x "$R$prefix/venv/bin/python" ]; then
        say "reusing the venv $R$prefix/venv"
    else
        run "$python" -m venv "$R$prefix/venv"
    fi
    # shellcheck disable=SC2086  # pip_args is a list of words
    run "$R$prefix/venv/bin/pip" install -q --disable-pip-version-check $pip_args "$source_dir[fast,view]"
fi

# 3. Units, link set-up, docs.
for unit in wmr-hil.target wmr-hil-router.service wmr-hil-camera.service wmr-hil-servo.service \
    wmr-hil-base@.service wmr-hil-sim-base@.service wmr-hil-robot@.service wmr-hil-view.service; do
    put 0644 "$deploy/$unit" "$units_dir/$unit"
done
put 0644 "$deploy/network/80-can.link" "$network_dir/80-can.link"
put 0644 "$deploy/udev/70-wmr-hil-cpu-latency.rules" "$R/etc/udev/rules.d/70-wmr-hil-cpu-latency.rules"
if [ "$live" = 1 ]; then
    # The rule for the device as it is now (no reboot); a host without udev keeps it root-only, and
    # the processes then run without the request (they say so in their log).
    if command -v udevadm >/dev/null; then
        run udevadm control --reload || say "warning: udevadm control --reload failed"
        run udevadm trigger --settle --action=add --sysname-match=cpu_dma_latency ||
            say "warning: udevadm trigger failed: /dev/cpu_dma_latency stays root-only until a reboot"
    else
        say "warning: no udevadm: /dev/cpu_dma_latency stays root-only ([host] cpu_dma_latency_us has no effect)"
    fi
fi
if [ "$bench" = 1 ]; then
    put 0644 "$deploy/network/80-vcan0.netdev" "$network_dir/80-vcan0.netdev"
    put 0644 "$deploy/network/80-vcan0.network" "$network_dir/80-vcan0.network"
else
    installed+=("/etc/systemd/network/80-$iface.network")
    if [ "$dry" = 1 ]; then
        printf '+ install -D -m 0644 %q %q   # Name=%s\n' "$deploy/network/80-can0.network" \
            "$network_dir/80-$iface.network" "$iface"
    else
        mkdir -p "$network_dir"
        sed "s/^Name=can0$/Name=$iface/" "$deploy/network/80-can0.network" > "$network_dir/80-$iface.network"
        chmod 0644 "$network_dir/80-$iface.network"
    fi
fi
for doc in README.md wmr-hil.toml uninstall.sh; do
    put "$([ "$doc" = uninstall.sh ] && echo 0755 || echo 0644)" "$deploy/$doc" "$share_dir/deploy/$doc"
done

# 4. The config: never overwrite the operator's; keep the shipped default beside it.
put 0644 "$deploy/wmr-hil.toml" "$config_dir/wmr-hil.toml.default"
if [ -e "$config_dir/wmr-hil.toml" ]; then
    say "keeping the existing $config_dir/wmr-hil.toml (the new default is wmr-hil.toml.default)"
elif [ "$dry" = 1 ]; then
    printf '+ install -m 0644 %q %q   # [base] can = "socketcan:%s"\n' "$deploy/wmr-hil.toml" \
        "$config_dir/wmr-hil.toml" "$iface"
else
    sed "s/^can = \"socketcan:can0\"$/can = \"socketcan:$iface\"/" "$deploy/wmr-hil.toml" > "$config_dir/wmr-hil.toml"
    chmod 0644 "$config_dir/wmr-hil.toml"
fi

# 5. The manifest uninstall.sh reads (units, network files, docs: not the config nor the state).
if [ "$dry" = 1 ]; then
    printf '+ write %q (%d files)\n' "$manifest" "${#installed[@]}"
else
    # A union with the previous run's: switching --can/--bench leaves files uninstall.sh must still find.
    { [ -f "$manifest" ] && cat "$manifest"; printf '%s\n' "${installed[@]}"; } | sort -u > "$manifest.new"
    mv "$manifest.new" "$manifest"
fi

# 6. Enable, and disable the services of an earlier run with another --can/--bench/--composed.
if [ "$enable" = 1 ]; then
    shopt -s nullglob
    for stale in "$units_dir"/wmr-hil.target.wants/wmr-hil-{base,sim-base,robot}@*.service \
        "$units_dir"/wmr-hil.target.wants/wmr-hil-{camera,servo}.service; do
        name=$(basename "$stale")
        [[ " ${services[*]} " == *" $name "* ]] && continue
        if [ "$live" = 1 ]; then
            run systemctl disable --now "$name"
        else
            run rm -f "$stale"
        fi
    done
    if [ "$live" = 1 ]; then
        run systemctl daemon-reload
        run systemctl enable wmr-hil.target "${services[@]}"
        if command -v udevadm >/dev/null; then
            run udevadm control --reload      # 80-can.link applies to interfaces that appear from now on
        else
            say "note: no udevadm (udev): 80-can.link is not applied; set txqueuelen by hand (README.md)"
        fi
        if [ "$networkd" = 1 ]; then
            run systemctl enable --now systemd-networkd.service
        fi
        if command -v networkctl >/dev/null \
            && { [ "$dry" = 1 ] || systemctl is-active --quiet systemd-networkd.service; }; then
            run networkctl reload
        else
            say "note: systemd-networkd is not running: $iface is not configured by 80-$iface.network" \
                "(--enable-networkd, or set it up yourself: README.md)"
        fi
    else
        link wmr-hil.target wmr-hil.target multi-user.target.wants
        for unit in "${services[@]}"; do
            link "$unit" "${unit/@*./@.}" wmr-hil.target.wants
        done
    fi
fi

say "done. Start: systemctl start wmr-hil.target   Status: systemctl status 'wmr-hil*'   Logs: journalctl -u 'wmr-hil*' -f"
