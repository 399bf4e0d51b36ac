#!/bin/sh
# Install firmware_py on a robot as the systemd service firmware-py. Run as root from a checkout:
#   sudo deploy/install.sh [--no-start] [--prefix DIR] [--user NAME] [--config PATH]
# Idempotent: run it again to update the code, the unit and the udev rules. It never overwrites
# an existing robot config.
#
# Environment (and the options' defaults):
#   PREFIX=/opt/firmware_py        the code, in its own venv: PREFIX/venv
#   SERVICE_USER=firmware_py       the system user (and group) the service runs as
#   CONFIG=/etc/firmware_py/robot.toml
#   SRC=<this checkout>            the project root (holds pyproject.toml)
#   ROBOT_TOML=SRC/deploy/robot.toml   the example config installed when CONFIG does not exist
#                                  (a follower; deploy/leader.toml for the leader)
#   FLEET_PASSPHRASE_FILE=         the fleet's signing passphrase (its first line), for every
#                                  robot after the first; without it a missing key is made
#                                  from a new passphrase (step 6)
#   DESTDIR=                       a root prefix for every path written (packaging, tests). With
#                                  DESTDIR set, the system steps below are skipped unless their
#                                  command is given explicitly (e.g. SYSTEMCTL=true).
#   PYTHON=python3 PIP=PREFIX/venv/bin/pip USERADD=useradd USERMOD=usermod GROUPADD=groupadd
#   UDEVADM=udevadm SYSTEMCTL=systemctl CHOWN=chown   the commands run (override to stub them out)
set -eu

usage() { sed -n '2,18s/^# \{0,1\}//p' "$0"; }

START=1
while [ $# -gt 0 ]; do
    case "$1" in
        --no-start) START=0 ;;
        --prefix) PREFIX=$2; shift ;;
        --user) SERVICE_USER=$2; shift ;;
        --config) CONFIG=$2; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown argument $1" >&2; usage >&2; exit 2 ;;
    esac
    shift
done

HERE=$(cd "$(dirname "$0")" && pwd)
SRC=${SRC:-$(dirname "$HERE")}
PREFIX=${PREFIX:-/opt/firmware_py}
SERVICE_USER=${SERVICE_USER:-firmware_py}
CONFIG=${CONFIG:-/etc/firmware_py/robot.toml}
ROBOT_TOML=${ROBOT_TOML:-$SRC/deploy/robot.toml}
DESTDIR=${DESTDIR:-}
UNIT=firmware-py.service

# A system command: the override if given, else the default, except under DESTDIR (skipped).
cmd() {  # cmd VALUE DEFAULT
    if [ -n "$1" ]; then echo "$1"; elif [ -n "$DESTDIR" ]; then echo ""; else echo "$2"; fi
}
PYTHON=$(cmd "${PYTHON:-}" python3)
PIP=$(cmd "${PIP:-}" "$PREFIX/venv/bin/pip")
USERADD=$(cmd "${USERADD:-}" useradd)
USERMOD=$(cmd "${USERMOD:-}" usermod)
GROUPADD=$(cmd "${GROUPADD:-}" groupadd)
UDEVADM=$(cmd "${UDEVADM:-}" udevadm)
SYSTEMCTL=$(cmd "${SYSTEMCTL:-}" systemctl)
CHOWN=$(cmd "${CHOWN:-}" chown)

say() { echo "install.sh: $*"; }
die() { echo "install.sh: error: $*" >&2; exit 1; }
run() { echo "+ $*"; "$@"; }                     # print, then run
sys() {                              # sys NAME CMD ARGS...: a system step, skipped if CMD is empty
    n=$1; c=$2; shift 2
    if [ -z "$c" ]; then say "skip (DESTDIR): $n $*"; return 0; fi
    run $c "$@"                      # $c unquoted: an override may carry arguments
}

case "$PREFIX$CONFIG" in *'|'*|*'&'*|*'\'*) die "PREFIX and CONFIG must not contain | & or \\" ;; esac
case "$SERVICE_USER" in root|'') die "the service must not run as root" ;; esac
case "$PREFIX" in /*) ;; *) die "PREFIX must be an absolute path: $PREFIX" ;; esac
case "$CONFIG" in /*) ;; *) die "CONFIG must be an absolute path: $CONFIG" ;; esac
[ -f "$SRC/pyproject.toml" ] || die "SRC=$SRC holds no pyproject.toml"
[ -n "$DESTDIR" ] || [ "$(id -u)" -eq 0 ] || die "run as root (or set DESTDIR for a staged install)"
say "SRC=$SRC PREFIX=$PREFIX user=$SERVICE_USER config=$CONFIG DESTDIR=${DESTDIR:-<none>}"

# 1. the system user: no login, no home of its own (its state is the unit's StateDirectory), in
#    dialout (the serial ports) and input (the encoder's event node), like the unit's
#    SupplementaryGroups=, so `sudo -u firmware_py ...` sees the same devices as the service.
if getent group input >/dev/null 2>&1; then :; else sys groupadd "$GROUPADD" --system input; fi
if getent passwd "$SERVICE_USER" >/dev/null 2>&1; then
    sys usermod "$USERMOD" --append --groups dialout,input "$SERVICE_USER"
else
    sys useradd "$USERADD" --system --user-group --no-create-home --home-dir /var/lib/firmware_py \
        --shell /usr/sbin/nologin --groups dialout,input "$SERVICE_USER"
fi

# 2. the code, in its own venv (pip reinstalls a local project on every run: an update)
run install -d -m 0755 "$DESTDIR$PREFIX"
sys python3 "$PYTHON" -m venv "$DESTDIR$PREFIX/venv"
sys pip "$PIP" install "$SRC"

# 3. the unit, rendered from the template
run install -d -m 0755 "$DESTDIR/etc/systemd/system"
say "render $HERE/$UNIT -> $DESTDIR/etc/systemd/system/$UNIT"
sed -e "s|@PREFIX@|$PREFIX|g" -e "s|@USER@|$SERVICE_USER|g" -e "s|@CONFIG@|$CONFIG|g" \
    "$HERE/$UNIT" > "$DESTDIR/etc/systemd/system/$UNIT.tmp"
if grep -n '@[A-Z_]*@' "$DESTDIR/etc/systemd/system/$UNIT.tmp" >&2; then
    rm -f "$DESTDIR/etc/systemd/system/$UNIT.tmp"; die "unsubstituted placeholders in $UNIT"
fi
chmod 0644 "$DESTDIR/etc/systemd/system/$UNIT.tmp"
mv -f "$DESTDIR/etc/systemd/system/$UNIT.tmp" "$DESTDIR/etc/systemd/system/$UNIT"

# 4. the udev rules: stable names for the devices
run install -D -m 0644 "$HERE/99-firmware-py.rules" "$DESTDIR/etc/udev/rules.d/99-firmware-py.rules"
sys udevadm "$UDEVADM" control --reload
# only the subsystems the rules touch: a change event re-applies the names and permissions
sys udevadm "$UDEVADM" trigger --action=change --subsystem-match=tty --subsystem-match=input
sys udevadm "$UDEVADM" settle --timeout=10

# 5. the robot's config: installed once, never overwritten
if [ -e "$DESTDIR$CONFIG" ]; then
    say "keep the existing config $DESTDIR$CONFIG"
else
    [ -f "$ROBOT_TOML" ] || die "no config at $CONFIG and no example $ROBOT_TOML to install"
    run install -D -m 0644 "$ROBOT_TOML" "$DESTDIR$CONFIG"
fi

# 6. the fleet's signing key, if the config names one ([link] signing_key_file): made once,
#    never overwritten. It is the SHA-256 of a passphrase, as MAVProxy's `signing key
#    PASSPHRASE` makes its key, so one passphrase gives every robot and base station of the
#    fleet the same key. The passphrase: FLEET_PASSPHRASE_FILE's first line (the fleet's, from
#    the first robot installed), else a new one, kept root-only in KEY.passphrase.
KEY_FILE=$(sed -n 's/^[[:space:]]*signing_key_file[[:space:]]*=[[:space:]]*"\([^"]*\)".*/\1/p' "$DESTDIR$CONFIG" | head -n 1)
if [ -z "$KEY_FILE" ]; then
    say "no [link] signing_key_file in $CONFIG: this robot's link is not signed"
elif [ -e "$DESTDIR$KEY_FILE" ]; then
    say "keep the existing signing key $DESTDIR$KEY_FILE"
else
    case "$KEY_FILE" in /*) ;; *) die "[link] signing_key_file must be an absolute path: $KEY_FILE" ;; esac
    run install -d -m 0755 "$(dirname "$DESTDIR$KEY_FILE")"
    if [ -n "${FLEET_PASSPHRASE_FILE:-}" ]; then
        [ -f "$FLEET_PASSPHRASE_FILE" ] || die "FLEET_PASSPHRASE_FILE=$FLEET_PASSPHRASE_FILE: no such file"
        PASSPHRASE=$(head -n 1 "$FLEET_PASSPHRASE_FILE")
        NEW_PASSPHRASE=0
    else
        PASSPHRASE=$(head -c 18 /dev/urandom | base64 | tr '+/' '-_')
        NEW_PASSPHRASE=1
    fi
    # MAVProxy takes the passphrase as one word of ASCII
    case "$PASSPHRASE" in ''|*[!!-~]*) die "the fleet passphrase must be printable ASCII without spaces" ;; esac
    (umask 077 && printf '%s' "$PASSPHRASE" | sha256sum | cut -c1-64 > "$DESTDIR$KEY_FILE.tmp")
    chmod 0640 "$DESTDIR$KEY_FILE.tmp"
    sys chown "$CHOWN" "root:$SERVICE_USER" "$DESTDIR$KEY_FILE.tmp"
    mv -f "$DESTDIR$KEY_FILE.tmp" "$DESTDIR$KEY_FILE"
    say "made the signing key $DESTDIR$KEY_FILE (0640, root:$SERVICE_USER)"
    if [ "$NEW_PASSPHRASE" -eq 1 ]; then
        (umask 077 && printf '%s\n' "$PASSPHRASE" > "$DESTDIR$KEY_FILE.passphrase")
        say "the fleet passphrase is in $DESTDIR$KEY_FILE.passphrase (root only): install the other robots"
        say "  with FLEET_PASSPHRASE_FILE=<a copy of it>; base stations: README, 'The fleet key'"
    fi
fi

# 7. systemd: load the unit; enable and start it (restart it if it runs: the new code and unit)
sys systemctl "$SYSTEMCTL" daemon-reload
if [ "$START" -eq 0 ]; then
    say "--no-start: not enabled; later: systemctl enable --now $UNIT"
elif [ -n "$SYSTEMCTL" ] && $SYSTEMCTL is-active --quiet "$UNIT"; then
    sys systemctl "$SYSTEMCTL" enable "$UNIT"
    sys systemctl "$SYSTEMCTL" restart "$UNIT"
else
    sys systemctl "$SYSTEMCTL" enable --now "$UNIT"
fi
say "done. Watch it: journalctl -u firmware-py -f; systemctl status firmware-py"
