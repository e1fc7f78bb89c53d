#!/usr/bin/env bash
# Install usv-edge onto a vessel computer (docs/vessel-install.md). Safe to run again: it upgrades the
# package, keeps an edited config, and changes nothing that is already right.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: deploy/install.sh [OPTIONS]

Installs usv-edge as a systemd service:
  /opt/usv-edge/venv/                  a virtualenv with usv-edge and its dependencies
  /opt/usv-edge/share/                 zenoh router and autopilot parameter examples, this guide
  /etc/usv-edge/usv-edge.toml          the vessel config (from deploy/config/usv-edge.example.toml;
                                       never overwritten: the current example is kept beside it
                                       as usv-edge.toml.example)
  /var/lib/usv-edge/models/            ONNX models (--model copies one in)
  /var/log/usv-edge/                   logs
  /etc/systemd/system/usv-edge.service the unit (systemd/usv-edge.service)
and a system user `usv-edge` in the groups video (cameras) and dialout (radar UART, autopilot link).

Options:
  --prefix DIR      install everything under DIR, with the paths inside the unit and config
                    pointing there (for tests and trial installs); DESTDIR=DIR does the same.
                    Under a prefix the system is not touched: no user, no chown, no systemctl.
  --source PATH     what pip installs: a checkout or a wheel (default: this script's checkout)
  --python PYTHON   interpreter for the virtualenv, 3.11 or newer (default: python3)
  --pip-args ARGS   extra pip arguments, e.g. offline from a wheel folder:
                    --pip-args "--no-index --find-links /media/usb/wheels"
  --model FILE      copy an ONNX model into the models folder (existing files are kept)
  --no-start        install and enable, but do not (re)start the service
  --uninstall       stop and remove the service, the virtualenv and the examples; keeps the
                    config, the models and the logs
  --purge           with --uninstall: also remove the config, models, logs and the user
  -h, --help        this text
EOF
}

ROOT="${DESTDIR:-}"
SOURCE=""
PYTHON="python3"
PIP_ARGS=""
MODEL=""
START=1
ACTION="install"
PURGE=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --prefix) ROOT="${2:?--prefix needs a directory}"; shift 2 ;;
        --source) SOURCE="${2:?--source needs a checkout or a wheel}"; shift 2 ;;
        --python) PYTHON="${2:?--python needs an interpreter}"; shift 2 ;;
        --pip-args) PIP_ARGS="${2?--pip-args needs a value}"; shift 2 ;;
        --model) MODEL="${2:?--model needs an .onnx file}"; shift 2 ;;
        --no-start) START=0; shift ;;
        --uninstall) ACTION="uninstall"; shift ;;
        --purge) PURGE=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
done
if [[ $PURGE -eq 1 && $ACTION != "uninstall" ]]; then
    echo "install.sh: --purge only goes with --uninstall" >&2; exit 2
fi

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
CHECKOUT="$(dirname "$HERE")"
SOURCE="${SOURCE:-$CHECKOUT}"
ROOT="${ROOT%/}"
if [[ -n "$ROOT" ]]; then
    mkdir -p "$ROOT"
    ROOT="$(cd "$ROOT" && pwd)"
fi

SERVICE_USER="usv-edge"
APP_DIR="$ROOT/opt/usv-edge"
VENV="$APP_DIR/venv"
SHARE="$APP_DIR/share"
CONF_DIR="$ROOT/etc/usv-edge"
STATE_DIR="$ROOT/var/lib/usv-edge"
MODELS="$STATE_DIR/models"
LOG_DIR="$ROOT/var/log/usv-edge"
UNIT="$ROOT/etc/systemd/system/usv-edge.service"

# The system itself (user, ownership, systemctl) is touched only by a real install as root.
SYSTEM=0
if [[ -z "$ROOT" ]]; then
    if [[ $EUID -ne 0 ]]; then
        echo "install.sh: installing into / needs root: run it with sudo (or use --prefix DIR to try it out)" >&2
        exit 1
    fi
    SYSTEM=1
fi

say() { echo "usv-edge install: $*"; }

# Paths inside installed files point to the prefix, so a prefix install is self-consistent.
relocate() {
    sed -e "s|/opt/usv-edge|$APP_DIR|g" -e "s|/etc/usv-edge|$CONF_DIR|g" \
        -e "s|/var/lib/usv-edge|$STATE_DIR|g" -e "s|/var/log/usv-edge|$LOG_DIR|g" "$1"
}

# Copy $1 to $2 with mode $3 unless identical; prints whether it changed.
put_file() {
    local tmp
    tmp="$(mktemp)"
    relocate "$1" >"$tmp"
    if [[ -f "$2" ]] && cmp -s "$tmp" "$2"; then
        rm -f "$tmp"
        return 1
    fi
    install -D -m "$3" "$tmp" "$2"
    rm -f "$tmp"
    say "wrote $2"
}

uninstall() {
    if [[ $SYSTEM -eq 1 ]] && command -v systemctl >/dev/null; then
        systemctl disable --now usv-edge.service 2>/dev/null || true
    fi
    rm -f "$UNIT"
    [[ $SYSTEM -eq 1 ]] && command -v systemctl >/dev/null && systemctl daemon-reload || true
    rm -rf "$APP_DIR"
    say "removed the service, $VENV and $SHARE"
    if [[ $PURGE -eq 1 ]]; then
        rm -rf "$CONF_DIR" "$STATE_DIR" "$LOG_DIR"
        say "purged $CONF_DIR, $STATE_DIR and $LOG_DIR"
        if [[ $SYSTEM -eq 1 ]] && id -u "$SERVICE_USER" >/dev/null 2>&1; then
            userdel "$SERVICE_USER"
            say "removed the user $SERVICE_USER"
        fi
    else
        say "kept $CONF_DIR, $MODELS and $LOG_DIR (add --purge to remove them)"
    fi
}

ensure_user() {
    if ! id -u "$SERVICE_USER" >/dev/null 2>&1; then
        useradd --system --home-dir /var/lib/usv-edge --no-create-home --shell /usr/sbin/nologin \
            --user-group "$SERVICE_USER"
        say "created the system user $SERVICE_USER"
    fi
    local group
    for group in video dialout; do
        getent group "$group" >/dev/null || groupadd --system "$group"
        if ! id -nG "$SERVICE_USER" | tr ' ' '\n' | grep -qx "$group"; then
            usermod -a -G "$group" "$SERVICE_USER"
            say "added $SERVICE_USER to the group $group"
        fi
    done
}

install_venv() {
    if ! "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        echo "install.sh: $PYTHON is missing or older than Python 3.11; pass --python /usr/bin/python3.11" >&2
        exit 1
    fi
    if [[ ! -x "$VENV/bin/python" ]]; then
        "$PYTHON" -m venv "$VENV"
        say "created the virtualenv $VENV"
    fi
    # shellcheck disable=SC2086  # PIP_ARGS is a list of arguments on purpose
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade $PIP_ARGS "$SOURCE"
    say "installed $("$VENV/bin/python" -m pip show usv-edge 2>/dev/null | sed -n 's/^Version: /usv-edge /p') from $SOURCE"
}

install_files() {
    local example="$CHECKOUT/deploy/config/usv-edge.example.toml"
    if [[ ! -f "$example" ]]; then
        echo "install.sh: $example is missing: run this script from a complete usv-edge checkout" >&2
        exit 1
    fi
    install -d -m 0755 "$SHARE"
    local file
    for file in "$CHECKOUT"/deploy/zenoh/* "$CHECKOUT"/deploy/autopilot/*; do
        put_file "$file" "$SHARE/$(basename "$(dirname "$file")")/$(basename "$file")" 0644 || true
    done
    put_file "$CHECKOUT/docs/vessel-install.md" "$SHARE/doc/vessel-install.md" 0644 || true
    install -d -m 0750 "$CONF_DIR" "$STATE_DIR" "$MODELS" "$LOG_DIR"
    put_file "$example" "$CONF_DIR/usv-edge.toml.example" 0640 || true  # always the current example
    if [[ ! -f "$CONF_DIR/usv-edge.toml" ]]; then
        put_file "$example" "$CONF_DIR/usv-edge.toml" 0640
    elif ! cmp -s "$CONF_DIR/usv-edge.toml" "$CONF_DIR/usv-edge.toml.example"; then
        say "kept your $CONF_DIR/usv-edge.toml; the current example is usv-edge.toml.example beside it"
    fi
    if [[ -n "$MODEL" ]]; then
        if [[ ! -f "$MODEL" ]]; then
            echo "install.sh: --model $MODEL: no such file" >&2
            exit 1
        fi
        if [[ -e "$MODELS/$(basename "$MODEL")" ]]; then
            say "kept the existing $MODELS/$(basename "$MODEL")"
        else
            install -m 0640 "$MODEL" "$MODELS/"
            say "copied the model to $MODELS/"
        fi
    fi
    if [[ $SYSTEM -eq 1 ]]; then
        chown root:"$SERVICE_USER" "$CONF_DIR" "$CONF_DIR"/usv-edge.toml*
        chown -R "$SERVICE_USER":"$SERVICE_USER" "$STATE_DIR" "$LOG_DIR"
    fi
    UNIT_CHANGED=0
    put_file "$CHECKOUT/systemd/usv-edge.service" "$UNIT" 0644 && UNIT_CHANGED=1 || true
}

start_service() {
    if [[ $SYSTEM -eq 0 ]]; then
        say "prefix install: skipped the user, ownership and systemctl (the system is untouched)"
        return
    fi
    if ! command -v systemctl >/dev/null; then
        say "no systemctl here: start it with $VENV/bin/usv-edge run --config $CONF_DIR/usv-edge.toml"
        return
    fi
    [[ $UNIT_CHANGED -eq 1 ]] && systemctl daemon-reload
    systemctl enable usv-edge.service >/dev/null
    if [[ $START -eq 1 ]]; then
        systemctl restart usv-edge.service
        say "started: follow it with journalctl -u usv-edge -f"
    else
        say "enabled, not started (--no-start): systemctl start usv-edge"
    fi
}

if [[ $ACTION == "uninstall" ]]; then
    uninstall
    exit 0
fi
[[ $SYSTEM -eq 1 ]] && ensure_user
install_venv
install_files
start_service
say "done: config $CONF_DIR/usv-edge.toml, models $MODELS, unit $UNIT"
