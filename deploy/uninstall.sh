#!/usr/bin/env bash
# Undo deploy/install.sh: stop and disable the units, remove them, the link set-up, the venv and the
# docs. Keeps the config (/etc/wmr-hil), the state (/var/lib/wmr-hil: the teach file) and the system
# user unless --purge (the user is always kept: files may still belong to it). Idempotent.
set -euo pipefail

usage() {
    cat <<'EOF'
usage: deploy/uninstall.sh [--prefix DIR] [--root DIR] [--purge] [--dry-run]
  --prefix DIR   where install.sh put the venv (default /opt/wmr-hil)
  --root DIR     the filesystem root install.sh was given; no systemctl calls then
  --purge        also remove /etc/wmr-hil and /var/lib/wmr-hil
  --dry-run      print what would be done, change nothing
EOF
}

prefix=/opt/wmr-hil
root=/
purge=0
dry=0
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) prefix=$2; shift 2 ;;
        --root) root=$2; shift 2 ;;
        --purge) purge=1; shift ;;
        --dry-run) dry=1; shift ;;
        -h | --help) usage; exit 0 ;;
        *) echo "uninstall.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    esac
done
case "$prefix" in /?*) ;; *) echo "uninstall.sh: --prefix must be absolute and not /" >&2; exit 2 ;; esac
root=$(cd "$root" && pwd)
R=${root%/}
live=0
[ -z "$R" ] && live=1
units_dir=$R/etc/systemd/system
manifest=$R$prefix/share/installed-files

if [ "$live" = 1 ] && [ "$dry" = 0 ] && [ "$(id -u)" != 0 ]; then
    echo "uninstall.sh: uninstalling from / needs root (or use --dry-run, or --root DIR)" >&2
    exit 1
fi
say() { echo "uninstall.sh: $*"; }
run() {
    if [ "$dry" = 1 ]; then
        printf '+'; printf ' %q' "$@"; printf '\n'
    else
        "$@"
    fi
}

# 1. Stop, then disable: the enablement symlinks are every wmr-hil-* link in a *.wants folder.
if [ "$live" = 1 ]; then
    run systemctl stop wmr-hil.target 'wmr-hil-*.service' || true
fi
shopt -s nullglob
for link in "$units_dir"/*.wants/wmr-hil*; do
    [ -L "$link" ] && run rm -f "$link"
done
[ -d "$units_dir/wmr-hil.target.wants" ] && run rmdir --ignore-fail-on-non-empty "$units_dir/wmr-hil.target.wants"

# 2. Every file install.sh recorded (units, network files, sysusers.d, docs); the fixed list if none.
if [ -f "$manifest" ]; then
    mapfile -t files < "$manifest"
else
    say "no $manifest: removing the default file set"
    files=(/etc/systemd/system/wmr-hil.target /etc/systemd/system/wmr-hil-router.service
        /etc/systemd/system/wmr-hil-camera.service /etc/systemd/system/wmr-hil-servo.service
        /etc/systemd/system/wmr-hil-base@.service /etc/systemd/system/wmr-hil-sim-base@.service
        /etc/systemd/system/wmr-hil-robot@.service /etc/systemd/system/wmr-hil-view.service
        /etc/systemd/network/80-can.link /etc/systemd/network/80-can0.network
        /etc/systemd/network/80-vcan0.netdev /etc/systemd/network/80-vcan0.network
        /etc/sysusers.d/wmr-hil.conf)
fi
for f in "${files[@]}"; do
    case "$f" in
        /etc/wmr-hil/*) ;;                              # the config: only with --purge, below
        /*) [ -e "$R$f" ] && run rm -f "$R$f" ;;
    esac
done
[ -d "$R$prefix" ] && run rm -rf "$R$prefix"
# The units' CacheDirectory= (numba's compiled dot kernel): derived data, rebuilt on the next start.
[ -e "$R/var/cache/wmr-hil" ] && run rm -rf "$R/var/cache/wmr-hil"

# 3. Config and state.
if [ "$purge" = 1 ]; then
    for d in /etc/wmr-hil /var/lib/wmr-hil /var/lib/private/wmr-hil; do
        [ -e "$R$d" ] && run rm -rf "$R$d"
    done
else
    say "kept /etc/wmr-hil and /var/lib/wmr-hil (--purge removes them) and the user wmr-hil"
fi

if [ "$live" = 1 ]; then
    run systemctl daemon-reload
    if command -v networkctl >/dev/null \
        && { [ "$dry" = 1 ] || systemctl is-active --quiet systemd-networkd.service; }; then
        run networkctl reload
    fi
fi
say "done"
