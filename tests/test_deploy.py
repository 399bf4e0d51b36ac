"""deploy/: the systemd unit (rendered by install.sh, checked by `systemd-analyze verify`), the
udev rules (`udevadm verify` where it exists, a line-by-line syntax check always) and
install.sh run into a temporary root (files land where expected; the config is installed once
and never overwritten)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_py.kernel.files import read_key

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "firmware-py.service"
RULES = DEPLOY / "99-firmware-py.rules"
INSTALL = DEPLOY / "install.sh"
STUBBED = {k: "true" for k in ("SYSTEMCTL", "UDEVADM", "USERADD", "USERMOD", "GROUPADD", "PIP", "PYTHON")}

# Lines `systemd-analyze verify` may print that are understood and harmless. None for this
# unit on systemd 252: it prints nothing. (It does not resolve User=/Group=/
# SupplementaryGroups=; those are looked up when the service starts, so the not-yet-created
# service user is not a warning. User=nobody would be: "Special user nobody configured, this is
# not safe!", and the unit does not use it.) Everything else fails the test: verify exits 0 for
# unknown keys and unparsable values ("..., ignoring"), so the output is what catches them.
VERIFY_ALLOWED: list[re.Pattern] = []


def _systemd_analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.fail("systemd-analyze not found: install the `systemd` package "
                    "(apt-get install systemd; CI installs it) to verify the unit")
    return exe


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> the values in order (keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None and "=" in line, f"malformed unit line: {raw!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(sections, section, key) -> str:
    values = sections[section].get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def _prefix_with_python(tmp: Path) -> Path:
    """A PREFIX whose venv/bin/python exists: a symlink to this interpreter."""
    prefix = tmp / "prefix"
    (prefix / "venv" / "bin").mkdir(parents=True)
    (prefix / "venv" / "bin" / "python").symlink_to(sys.executable)
    return prefix


def _robot_toml(tmp: Path) -> dict[str, str]:
    """deploy/robot.toml if the runtime's author has written it, else a placeholder in tmp."""
    if (DEPLOY / "robot.toml").is_file():
        return {}
    placeholder = tmp / "robot.toml"
    placeholder.write_text("# placeholder for the test: deploy/robot.toml is not written yet\n")
    return {"ROBOT_TOML": str(placeholder)}


def run_install(tmp: Path, *args: str, **env: str) -> subprocess.CompletedProcess:
    base = {"PATH": os.environ.get("PATH", "/usr/sbin:/usr/bin:/sbin:/bin"), "LC_ALL": "C"}
    return subprocess.run(["sh", str(INSTALL), *args], env={**base, **env}, cwd=tmp,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture
def installed(tmp_path):
    """install.sh into DESTDIR=tmp/root with every system command stubbed with `true`."""
    prefix = _prefix_with_python(tmp_path)
    env = {"DESTDIR": str(tmp_path / "root"), "PREFIX": str(prefix), **STUBBED, **_robot_toml(tmp_path)}
    proc = run_install(tmp_path, **env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return tmp_path / "root", prefix, env, proc


def verify_problems(unit_path: Path) -> list[str]:
    proc = subprocess.run([_systemd_analyze(), "verify", "--man=no", str(unit_path)],
                          capture_output=True, text=True, timeout=60)
    lines = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    problems = [ln for ln in lines if not any(p.search(ln) for p in VERIFY_ALLOWED)]
    if proc.returncode != 0:
        problems.insert(0, f"systemd-analyze verify exited {proc.returncode}")
    return problems


# --- the unit ------------------------------------------------------------------------------


def test_rendered_unit_passes_systemd_analyze_verify(installed):
    root, prefix, _, _ = installed
    unit = root / "etc/systemd/system/firmware-py.service"
    assert verify_problems(unit) == []
    text = unit.read_text()
    assert not re.search(r"@[A-Z_]+@", text)
    assert f"ExecStart={prefix}/venv/bin/python -m firmware_py run --config /etc/firmware_py/robot.toml" in text


def test_the_verify_check_catches_what_verify_only_warns_about(installed, tmp_path):
    """verify exits 0 on an unknown key or a bad value; the output check must not."""
    root, _, _, _ = installed
    text = (root / "etc/systemd/system/firmware-py.service").read_text()
    broken = tmp_path / "broken" / "firmware-py.service"
    broken.parent.mkdir()
    broken.write_text(text.replace("WatchdogSec=2s", "WatchdogSecs=2s\nLimitRTPRIO=high"))
    problems = verify_problems(broken)
    assert any("WatchdogSecs" in p for p in problems) and any("LimitRTPRIO" in p or "high" in p for p in problems)


def test_unit_settings():
    u = parse_unit(UNIT.read_text())
    s = u["Service"]
    assert one(u, "Service", "Type") == "notify"
    assert one(u, "Service", "NotifyAccess") == "main"
    assert one(u, "Service", "WatchdogSec") == "2s"
    assert one(u, "Service", "Restart") == "on-failure"
    assert one(u, "Service", "RestartSec") == "1s"
    assert "2" in one(u, "Service", "RestartPreventExitStatus").split()     # a config error: no restart loop
    assert int(one(u, "Unit", "StartLimitBurst")) > 0 and one(u, "Unit", "StartLimitIntervalSec")
    assert one(u, "Service", "ExecStart") == "@PREFIX@/venv/bin/python -m firmware_py run --config @CONFIG@"
    assert one(u, "Service", "User") == "@USER@" and one(u, "Service", "Group") == "@USER@"
    assert "dialout" in one(u, "Service", "SupplementaryGroups").split()
    assert one(u, "Service", "StateDirectory") == "firmware_py"
    assert one(u, "Service", "ReadWritePaths") == "/var/lib/firmware_py"
    env = " ".join(s["Environment"]).split()
    assert "OPENBLAS_NUM_THREADS=1" in env and "PYTHONUNBUFFERED=1" in env
    assert one(u, "Service", "KillSignal") == "SIGINT"
    assert one(u, "Service", "TimeoutStopSec") == "5s"
    assert one(u, "Service", "ProtectSystem") == "strict"
    assert one(u, "Service", "ProtectHome") == "yes" and one(u, "Service", "PrivateTmp") == "yes"
    assert one(u, "Service", "NoNewPrivileges") == "yes"
    # real time for the unprivileged user: by the rlimits, with no capability at all
    assert 1 <= int(one(u, "Service", "LimitRTPRIO")) <= 99
    assert one(u, "Service", "LimitMEMLOCK") == "infinity"
    assert one(u, "Service", "CapabilityBoundingSet") == ""
    assert one(u, "Service", "AmbientCapabilities") == ""
    # what would break the runtime must stay out
    for key in ("RestrictRealtime", "PrivateDevices", "DevicePolicy", "DeviceAllow", "ProtectClock",
                "MemoryDenyWriteExecute", "PrivateUsers", "PrivateNetwork"):
        assert key not in s, f"{key}= would break the runtime (see the unit's comments)"
    assert one(u, "Install", "WantedBy") == "multi-user.target"


def test_rendered_user_is_not_root(installed, tmp_path):
    root, _, env, _ = installed
    u = parse_unit((root / "etc/systemd/system/firmware-py.service").read_text())
    assert one(u, "Service", "User") not in ("root", "0")
    proc = run_install(tmp_path, "--user", "root", **env)
    assert proc.returncode != 0 and "must not run as root" in proc.stderr


# --- the udev rules ------------------------------------------------------------------------

MATCH_ONLY = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER", "DRIVERS",
              "ATTRS", "TAGS", "CONST", "TEST", "PROGRAM", "RESULT"}
ASSIGN_ONLY = {"OWNER", "GROUP", "MODE", "SECLABEL", "RUN", "LABEL", "GOTO", "IMPORT", "OPTIONS"}
BOTH = {"NAME", "SYMLINK", "ATTR", "SYSCTL", "ENV", "TAG"}
NEEDS_ATTR = {"ATTR", "ATTRS", "ENV", "SYSCTL", "IMPORT", "SECLABEL", "CONST"}
TOKEN = re.compile(r'\s*(?P<key>[A-Z]+)(?:\{(?P<attr>[^{}"]+)\})?(?P<op>==|!=|\+=|-=|:=|=)'
                   r'"(?P<value>(?:[^"\\]|\\.)*)"\s*(?P<sep>,|$)')


def parse_rule(line: str) -> list[tuple[str, str | None, str, str]]:
    """A rule line -> [(key, attr, op, value)]; AssertionError on anything malformed."""
    tokens, pos = [], 0
    while pos < len(line):
        m = TOKEN.match(line, pos)
        assert m, f"malformed at column {pos}: {line[pos:]!r} in {line!r}"
        key, attr, op = m["key"], m["attr"], m["op"]
        assert key in MATCH_ONLY | ASSIGN_ONLY | BOTH, f"unknown key {key} in {line!r}"
        assert (attr is not None) == (key in NEEDS_ATTR) or key in {"RUN", "TEST"}, f"{key}{{}} in {line!r}"
        if key in MATCH_ONLY:
            assert op in ("==", "!="), f"{key} is a match key, not {op}: {line!r}"
        if key in ASSIGN_ONLY:
            assert op in ("=", "+=", "-=", ":="), f"{key} is an assignment, not {op}: {line!r}"
        if key in ("LABEL", "GOTO"):
            assert op == "=" and m["value"], line
        if key == "MODE":
            assert re.fullmatch(r"0[0-7]{3}", m["value"]), f"MODE {m['value']!r} in {line!r}"
        tokens.append((key, attr, op, m["value"]))
        pos = m.end()
        if m["sep"] == "":
            break
    assert pos >= len(line.rstrip()), f"trailing text in {line!r}"
    return tokens


@pytest.mark.parametrize("bad", [
    'KERNEL="ttyS0", SYMLINK+="mnav"',              # assignment to a match-only key
    'KERNEL=="ttyS0", GROUP=="dialout"',            # a match on an assignment-only key
    'KERNEL=="ttyS0", SYMLINK+=mnav',               # unquoted value
    'KERNEL=="ttyS0" SYMLINK+="mnav"',              # missing comma
    'KERNEL=="ttyS0", MODE="660"',                  # not an octal mode
    'KERNEL=="ttyS0", SYMLNK+="mnav"',              # unknown key
    'ATTRS=="1ffb", SYMLINK+="maestro"',            # ATTRS without {attribute}
])
def test_rule_checker_rejects_malformed_lines(bad):
    with pytest.raises(AssertionError):
        parse_rule(bad)


def rules(include_commented: bool = False) -> list[list[tuple]]:
    out = []
    for raw in RULES.read_text().splitlines():
        line = raw.strip()
        if include_commented and re.match(r"#\s*(SUBSYSTEM|KERNEL|ACTION)", line):
            line = line.lstrip("#").strip()              # the commented alternatives must parse too
        if not line or line.startswith("#"):
            continue
        out.append(parse_rule(line))
    return out


def _udevadm_verify() -> str | None:
    exe = shutil.which("udevadm")
    if exe is None:
        return None
    probe = subprocess.run([exe, "verify", "--help"], capture_output=True, text=True)
    return exe if probe.returncode == 0 else None     # `udevadm verify` is systemd >= 253


def test_rules_are_well_formed():
    parsed = rules(include_commented=True)
    labels = {v for r in parsed for k, _, _, v in r if k == "LABEL"}
    gotos = {v for r in parsed for k, _, _, v in r if k == "GOTO"}
    assert gotos <= labels, f"GOTO without LABEL: {gotos - labels}"
    exe = _udevadm_verify()
    if exe is not None:
        # names (the input group may not exist on a build machine) are resolved on the robot
        proc = subprocess.run([exe, "verify", "--resolve-names=never", str(RULES)],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stdout + proc.stderr


def _rule_with(parsed, key, value):
    found = [r for r in parsed if (key, None, "+=", value) in r]
    assert len(found) == 1, f"{key}+={value!r}: {len(found)} rules"
    return {(k, a): v for k, a, _, v in found[0]}


def test_rules_name_the_devices():
    parsed = rules()
    mnav = _rule_with(parsed, "SYMLINK", "mnav")
    assert mnav[("KERNEL", None)] == "ttyS0"
    modem = _rule_with(parsed, "SYMLINK", "modem")
    assert modem[("KERNEL", None)] == "ttyS1"
    maestro = _rule_with(parsed, "SYMLINK", "maestro")
    assert maestro[("ATTRS", "idVendor")] == "1ffb"
    assert set(maestro[("ATTRS", "idProduct")].split("|")) == {"0089", "008a", "008b", "008c"}
    assert maestro[("ENV", "ID_USB_INTERFACE_NUM")] == "00"       # the command port
    for rule in (mnav, modem, maestro):
        assert rule[("SUBSYSTEM", None)] == "tty"
        assert rule[("GROUP", None)] == "dialout" and rule[("MODE", None)] == "0660"
    encoder = _rule_with(parsed, "SYMLINK", "input/wheel_encoder")
    assert encoder[("SUBSYSTEM", None)] == "input" and encoder[("DRIVERS", None)] == "rotary-encoder"
    assert encoder[("MODE", None)] in ("0640", "0660")
    # the FTDI alternatives are there, commented out
    alternatives = [r for r in rules(include_commented=True) if r not in parsed]
    assert {dict(((k, a), v) for k, a, _, v in r)[("SYMLINK", None)] for r in alternatives} == {"mnav", "modem"}


def test_groups_are_consistent_between_rules_unit_and_install():
    groups = {v for r in rules(include_commented=True) for k, _, _, v in r if k == "GROUP"}
    unit = parse_unit(UNIT.read_text())
    supplementary = set(one(unit, "Service", "SupplementaryGroups").split())
    assert groups <= supplementary, f"rules give {groups}, the unit has {supplementary}"
    m = re.findall(r"--groups (\S+)", INSTALL.read_text())
    assert m and all(set(g.split(",")) == supplementary for g in m)
    # the unit waits for the devices the rules name
    wants = set(one(unit, "Unit", "Wants").split())
    assert wants == set(one(unit, "Unit", "After").split())
    links = {v for r in rules() for k, _, _, v in r if k == "SYMLINK"}
    escaped = {"dev-" + link.replace("/", "-") + ".device" for link in links}
    assert wants == escaped


# --- install.sh ----------------------------------------------------------------------------


def test_install_lands_files_and_never_overwrites_the_config(installed, tmp_path):
    root, prefix, env, first = installed
    unit = root / "etc/systemd/system/firmware-py.service"
    rules_file = root / "etc/udev/rules.d/99-firmware-py.rules"
    config = root / "etc/firmware_py/robot.toml"
    for path in (unit, rules_file, config):
        assert path.is_file(), path
        assert path.stat().st_mode & 0o777 == 0o644, path
    assert (root / str(prefix).lstrip("/")).is_dir()
    assert rules_file.read_bytes() == RULES.read_bytes()
    source = Path(env.get("ROBOT_TOML", DEPLOY / "robot.toml"))
    assert config.read_bytes() == source.read_bytes()
    # it says what it does, and ran the (stubbed) system steps
    for step in ("+ true daemon-reload", "+ true control --reload", "+ true trigger",
                 f"+ true install {REPO}", f"+ true -m venv {root}{prefix}/venv",
                 "+ true --system --user-group"):
        assert step in first.stdout, step
    assert not list(unit.parent.glob("*.tmp"))

    # a robot's own edits survive a second run; everything else is the same
    key_before = (root / "etc/firmware_py/fleet.key").read_bytes()
    config.write_text("# this robot's own settings\n")
    unit_before = unit.read_bytes()
    second = run_install(tmp_path, **env)
    assert second.returncode == 0, second.stdout + second.stderr
    assert config.read_text() == "# this robot's own settings\n"
    assert "keep the existing config" in second.stdout
    assert unit.read_bytes() == unit_before
    assert (root / "etc/firmware_py/fleet.key").read_bytes() == key_before
    assert "no [link] signing_key_file" in second.stdout        # its own config names none
    third = run_install(tmp_path, **{**env, "CONFIG": "/etc/firmware_py/other.toml"})
    assert "keep the existing signing key" in third.stdout      # a config naming the key: kept
    (root / "etc/firmware_py/other.toml").unlink()
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == sorted(["etc/firmware_py/robot.toml", "etc/systemd/system/firmware-py.service",
                            "etc/udev/rules.d/99-firmware-py.rules", "etc/firmware_py/fleet.key",
                            "etc/firmware_py/fleet.key.passphrase"])


def test_install_no_start_and_destdir_skips(tmp_path):
    prefix = _prefix_with_python(tmp_path)
    env = {"DESTDIR": str(tmp_path / "root"), "PREFIX": str(prefix), **_robot_toml(tmp_path)}
    proc = run_install(tmp_path, "--no-start", **env)           # no command overrides
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for skipped in ("skip (DESTDIR): useradd", "skip (DESTDIR): pip install",
                    "skip (DESTDIR): udevadm control --reload", "skip (DESTDIR): systemctl daemon-reload"):
        assert skipped in proc.stdout, skipped
    assert "--no-start" in proc.stdout and "enable --now" not in proc.stdout.replace("later: systemctl enable --now", "")
    assert (tmp_path / "root/etc/systemd/system/firmware-py.service").is_file()


def test_install_refuses_without_an_example_config(tmp_path):
    env = {"DESTDIR": str(tmp_path / "root"), "PREFIX": str(tmp_path / "p"), **STUBBED,
           "ROBOT_TOML": str(tmp_path / "missing.toml")}
    proc = run_install(tmp_path, **env)
    assert proc.returncode != 0 and "no example" in proc.stderr


# --- the fleet key and a first start --------------------------------------------------------


def mavproxy_key(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing key PASSPHRASE`` sets (its own function)."""
    from MAVProxy.modules.mavproxy_signing import SigningModule
    return SigningModule.passphrase_to_key(None, passphrase)


def test_install_makes_the_fleet_key_from_a_new_passphrase_the_way_mavproxy_does(installed):
    root, _, _, proc = installed
    key, phrase = root / "etc/firmware_py/fleet.key", root / "etc/firmware_py/fleet.key.passphrase"
    assert key.stat().st_mode & 0o777 == 0o640 and phrase.stat().st_mode & 0o777 == 0o600
    passphrase = phrase.read_text().strip()
    assert len(passphrase) >= 20 and " " not in passphrase
    assert read_key(key) == mavproxy_key(passphrase)
    assert "FLEET_PASSPHRASE_FILE" in proc.stdout


def test_install_with_the_fleets_passphrase_gives_every_robot_the_same_key(tmp_path):
    keys = []
    for robot, toml in (("leader", DEPLOY / "leader.toml"), ("f1", DEPLOY / "robot.toml")):
        (tmp_path / robot).mkdir()
        (tmp_path / "fleet.passphrase").write_text("correct-horse-battery-staple\n")
        env = {"DESTDIR": str(tmp_path / robot / "root"), "PREFIX": str(_prefix_with_python(tmp_path / robot)),
               **STUBBED, "ROBOT_TOML": str(toml), "FLEET_PASSPHRASE_FILE": str(tmp_path / "fleet.passphrase")}
        proc = run_install(tmp_path / robot, **env)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert not (tmp_path / robot / "root/etc/firmware_py/fleet.key.passphrase").exists()
        keys.append(read_key(tmp_path / robot / "root/etc/firmware_py/fleet.key"))
    assert keys[0] == keys[1] == mavproxy_key("correct-horse-battery-staple")


def test_install_refuses_a_passphrase_mavproxy_cannot_take(tmp_path):
    (tmp_path / "p").write_text("two words\n")
    env = {"DESTDIR": str(tmp_path / "root"), "PREFIX": str(_prefix_with_python(tmp_path)), **STUBBED,
           "FLEET_PASSPHRASE_FILE": str(tmp_path / "p")}
    proc = run_install(tmp_path, **env)
    assert proc.returncode != 0 and "printable ASCII without spaces" in proc.stderr
    assert not (tmp_path / "root/etc/firmware_py/fleet.key").exists()


@pytest.mark.parametrize("toml", ["robot.toml", "leader.toml"])
def test_the_installed_config_starts_and_without_its_key_is_a_config_error(tmp_path, toml):
    """A first deployment: install.sh into a root, then the installed config (its key path
    moved into that root) starts the runtime; with the key gone it exits 2, naming the file,
    which the unit does not restart (RestartPreventExitStatus=2)."""
    root = tmp_path / "root"
    env = {"DESTDIR": str(root), "PREFIX": str(_prefix_with_python(tmp_path)), **STUBBED, "ROBOT_TOML": str(DEPLOY / toml)}
    assert run_install(tmp_path, **env).returncode == 0
    config = root / "etc/firmware_py/robot.toml"
    config.write_text(config.read_text().replace('"/etc/firmware_py/fleet.key"', f'"{root}/etc/firmware_py/fleet.key"'))
    run = [sys.executable, "-m", "firmware_py", "run", "--config", str(config), "--duration", "1.5"]
    started = subprocess.run(run, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert started.returncode == 0, started.stderr
    assert "stopped (duration)" in started.stderr       # its devices absent, the loop ran and stopped cleanly
    (root / "etc/firmware_py/fleet.key").unlink()
    refused = subprocess.run(run, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert refused.returncode == 2 and f"{root}/etc/firmware_py/fleet.key" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
