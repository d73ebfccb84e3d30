"""Tests of the systemd unit and the udev rules in systemd/.

``systemd-analyze verify`` checks the unit where it is installed (it exits 0
on unknown keys and bad values, so any output on stderr fails the test).
Where it is not, the unit is checked against the directive names it may use.
The required settings are checked from the parsed file in both cases, and
``systemd-analyze security --offline=yes`` scores the sandbox (at most
:data:`MAX_EXPOSURE`).
"""

from __future__ import annotations

import inspect
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from reflexd.daemon.cli.commands import EXIT_REFUSED
from reflexd.daemon.loop import runner

SYSTEMD = Path(__file__).resolve().parents[2] / "systemd"
UNIT = SYSTEMD / "reflexd.service"
RULES = SYSTEMD / "99-reflexd.rules"


def parse_unit(text: str) -> dict[str, list[tuple[str, str]]]:
    """A unit file as ``section -> [(key, value), ...]``, keys in file order
    (systemd allows a key more than once, which configparser does not)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    pending = ""
    for n, raw in enumerate(text.splitlines(), 1):
        line = pending + raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if line.startswith("["):
            assert line.endswith("]"), f"line {n}: bad section header {line!r}"
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"line {n}: {line!r} outside a section"
        key, eq, value = line.partition("=")
        assert eq, f"line {n}: {line!r} is not KEY=value"
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit: dict[str, list[tuple[str, str]]], section: str, key: str) -> str:
    vs = values(unit, section, key)
    assert len(vs) == 1, f"[{section}] {key}: expected one value, got {vs}"
    return vs[0]


#: Every directive the unit may use. A new directive goes here once it is
#: checked against systemd.unit(5), systemd.service(5), systemd.exec(5),
#: systemd.kill(5) and systemd.resource-control(5).
KNOWN = {
    "Unit": {"Description", "Documentation", "After", "Before", "Wants", "Requires", "BindsTo",
             "PartOf", "Conflicts", "StartLimitIntervalSec", "StartLimitBurst", "ConditionPathExists"},
    "Service": {
        "Type", "NotifyAccess", "ExecStart", "ExecStartPre", "ExecStop", "WatchdogSec", "Restart",
        "RestartSec", "RestartPreventExitStatus", "SuccessExitStatus", "TimeoutStartSec",
        "TimeoutStopSec", "KillSignal", "KillMode", "SendSIGKILL", "User", "Group",
        "SupplementaryGroups", "LimitRTPRIO", "LimitMEMLOCK", "LimitNOFILE", "RuntimeDirectory",
        "RuntimeDirectoryMode", "StateDirectory", "StateDirectoryMode", "LogsDirectory",
        "ConfigurationDirectory", "UMask", "Environment", "EnvironmentFile", "WorkingDirectory",
        "ProtectSystem", "ProtectHome", "PrivateTmp", "NoNewPrivileges", "ProtectKernelTunables",
        "ProtectKernelModules", "ProtectKernelLogs", "ProtectControlGroups", "ProtectClock",
        "ProtectHostname", "RestrictSUIDSGID", "LockPersonality", "DevicePolicy", "DeviceAllow",
        "RestrictAddressFamilies", "ReadWritePaths", "ReadOnlyPaths", "BindReadOnlyPaths",
        "PrivateMounts", "RestrictNamespaces", "RemoveIPC", "CapabilityBoundingSet",
        "AmbientCapabilities", "ProtectProc", "SystemCallFilter", "SystemCallErrorNumber",
        "SystemCallArchitectures", "IPAddressDeny",
    },
    "Install": {"WantedBy", "RequiredBy", "Alias"},
}


@pytest.fixture(scope="module")
def unit() -> dict[str, list[tuple[str, str]]]:
    return parse_unit(UNIT.read_text())


def test_required_settings(unit):
    s = "Service"
    assert one(unit, s, "Type") == "notify"
    assert one(unit, s, "NotifyAccess") == "main"
    exec_start = one(unit, s, "ExecStart")
    # --serve: the daemon starts IDLE and moves only for a task sent over the socket
    assert re.fullmatch(r"/usr/bin/env reflexd run --serve --config (%E|/etc)/reflexd/reflexd\.toml",
                        exec_start)
    assert one(unit, s, "WatchdogSec") == "2"
    # a restart cannot move the arm: it starts IDLE, and a latched stop refuses with 2
    assert one(unit, s, "Restart") == "on-failure"
    assert one(unit, s, "RestartSec") == "2"
    assert one(unit, s, "RestartPreventExitStatus") == str(EXIT_REFUSED) == "2"
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 1
    assert seconds(one(unit, "Unit", "StartLimitIntervalSec")) > 0
    assert one(unit, s, "LimitRTPRIO") == "95"
    assert one(unit, s, "LimitMEMLOCK") == "infinity"
    assert one(unit, s, "RuntimeDirectory") == "reflexd"
    assert one(unit, s, "RuntimeDirectoryMode") == "0750"
    assert one(unit, s, "StateDirectory") == "reflexd"
    assert one(unit, s, "User") == "reflexd"
    assert one(unit, s, "Group") == "reflexd"
    assert "dialout" in one(unit, s, "SupplementaryGroups").split()
    assert one(unit, s, "ProtectSystem") == "strict"
    assert one(unit, s, "ProtectHome") == "true"
    assert one(unit, s, "NoNewPrivileges") == "true"
    assert one(unit, s, "PrivateTmp") == "true"
    assert one(unit, s, "DevicePolicy") == "closed"
    assert sorted(values(unit, s, "DeviceAllow")) == [
        "/dev/cpu_dma_latency w", "char-ttyACM rw", "char-ttyUSB rw"]
    assert sorted(one(unit, s, "RestrictAddressFamilies").split()) == [
        "AF_BLUETOOTH", "AF_CAN", "AF_NETLINK", "AF_UNIX"]
    assert one(unit, s, "KillSignal") == "SIGTERM"
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def seconds(text: str) -> float:
    """A systemd time span (``30``, ``30s``, ``1min 30s``, ``500ms``) in seconds."""
    scale = {"": 1.0, "s": 1.0, "sec": 1.0, "ms": 1e-3, "m": 60.0, "min": 60.0, "h": 3600.0}
    parts = re.findall(r"(\d+(?:\.\d+)?)\s*([a-z]*)", text)
    assert parts and "".join(n + u for n, u in parts) == text.replace(" ", ""), f"bad time span {text!r}"
    return sum(float(n) * scale[u] for n, u in parts)


def test_the_stop_timeout_covers_the_shutdown_budget(unit):
    # the manager must not SIGKILL a daemon that still closes its log
    assert seconds(one(unit, "Service", "TimeoutStopSec")) >= runner.SHUTDOWN_BUDGET_S
    parts = (runner.STOP_RAMP_ALLOWANCE_S, runner.ARM_CLOSE_S, runner.SERVER_STOP_S, runner.EMG_CLOSE_S,
             runner.LOG_CLOSE_S, runner.LOG_KILL_GRACE_S)
    assert runner.SHUTDOWN_BUDGET_S == pytest.approx(sum(parts))
    assert f"{runner.SHUTDOWN_BUDGET_S:.1f} s" in UNIT.read_text()  # the comment states the sum


def test_the_close_path_keeps_to_the_budget():
    # each part of the budget is the timeout the close path uses
    from reflexd.daemon.runlog import logger
    from reflexd.daemon.safety.types import SupervisorConfig
    from reflexd.drivers.myo.link import MyoLink
    from reflexd.drivers.touch.config import TouchConfig

    close = inspect.getsource(runner.Runner._close)
    assert "r.server.stop(SERVER_STOP_S)" in close and "r.logger.close(LOG_CLOSE_S)" in close
    assert inspect.signature(MyoLink.join).parameters["timeout_s"].default == runner.EMG_CLOSE_S
    assert logger._KILL_GRACE_S == runner.LOG_KILL_GRACE_S
    assert 2 * TouchConfig().stall_timeout_s <= runner.ARM_CLOSE_S
    assert SupervisorConfig().stop_ramp_s <= runner.STOP_RAMP_ALLOWANCE_S


#: The highest ``systemd-analyze security`` exposure the unit may score (0 best, 10 worst).
MAX_EXPOSURE = 2.5


def test_the_sandbox_scores_at_most_max_exposure():
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed: the exposure score cannot be computed")
    p = subprocess.run([analyze, "security", "--offline=yes", "--no-pager", str(UNIT)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    m = re.search(r"Overall exposure level for reflexd\.service: (\d+(?:\.\d+)?)", p.stdout)
    assert m, p.stdout + p.stderr
    assert float(m.group(1)) <= MAX_EXPOSURE, p.stdout


def test_the_hardening_settings(unit):
    s = "Service"
    # no capability: realtime comes from the limits, CAN and BlueZ need none
    assert values(unit, s, "CapabilityBoundingSet") == [""]
    assert values(unit, s, "AmbientCapabilities") == [""]
    # the system calls a service needs, realtime's (sched_setscheduler, mlockall) among them
    assert values(unit, s, "SystemCallFilter") == ["@system-service", "~@privileged"]
    assert one(unit, s, "SystemCallErrorNumber") == "EPERM"
    assert one(unit, s, "SystemCallArchitectures") == "native"
    assert one(unit, s, "ProtectProc") == "invisible"
    assert one(unit, s, "RestrictNamespaces") == "true"
    assert one(unit, s, "PrivateMounts") == "true"
    assert one(unit, s, "IPAddressDeny") == "any"
    assert one(unit, s, "UMask") == "0027"


def test_settings_that_would_break_the_daemon_are_absent(unit):
    keys = {k for k, _ in unit["Service"]}
    # The daemon asks for FIFO for itself (with SCHED_RESET_ON_FORK); a
    # unit-wide policy would put the log writer under FIFO too.
    assert "CPUSchedulingPolicy" not in keys and "CPUSchedulingPriority" not in keys
    # These would refuse SCHED_FIFO, hide the ttys, or block D-Bus and the socket.
    assert values(unit, "Service", "RestrictRealtime") in ([], ["false"], ["no"])
    assert values(unit, "Service", "PrivateDevices") in ([], ["false"], ["no"])
    assert "PrivateNetwork" not in keys and "MemoryDenyWriteExecute" not in keys
    # the dialout group of the ttys would map to nogroup; /proc/cpuinfo would be hidden
    assert "PrivateUsers" not in keys and "ProcSubset" not in keys


def lint(text: str) -> list[str]:
    """Problems of a unit: sections or directives not in :data:`KNOWN`."""
    problems = []
    for section, items in parse_unit(text).items():
        if section not in KNOWN:
            problems.append(f"unknown section [{section}]")
            continue
        problems += [f"[{section}] unknown key {k!r}" for k, _ in items if k not in KNOWN[section]]
    return problems


def verify(tmp_path: Path, text: str) -> tuple[int, str]:
    """``systemd-analyze verify`` on a copy of the unit whose ExecStart runs
    an existing binary (verify checks that the binary exists)."""
    new, n = re.subn(r"^ExecStart=/usr/bin/env reflexd\b", "ExecStart=/bin/true", text, flags=re.M)
    assert n == 1, "ExecStart not found"
    copy = tmp_path / "reflexd.service"
    copy.write_text(new)
    p = subprocess.run([shutil.which("systemd-analyze") or "systemd-analyze", "verify", "--man=no",
                        str(copy)], capture_output=True, text=True, timeout=60)
    return p.returncode, p.stderr.strip()


TYPOS = [("ProtectSystem=strict", "ProtectSytem=strict"), ("NotifyAccess=main", "NotifyAcces=main")]


def test_unit_verifies(tmp_path):
    text = UNIT.read_text()
    if shutil.which("systemd-analyze"):
        rc, err = verify(tmp_path, text)
        assert (rc, err) == (0, "")
    else:
        assert lint(text) == []


@pytest.mark.parametrize("good, bad", TYPOS)
def test_the_check_catches_a_typo(tmp_path, good, bad):
    text = UNIT.read_text()
    assert good in text
    text = text.replace(good, bad)
    if shutil.which("systemd-analyze"):
        rc, err = verify(tmp_path, text)
        assert err, "systemd-analyze printed nothing for a typo"
    else:
        assert lint(text)


def test_lint_knows_every_directive_of_the_unit():
    # keeps the fallback list in step with the unit where systemd-analyze exists too
    assert lint(UNIT.read_text()) == []


# ---------------------------------------------------------------------------
# udev rules

_TOKEN = re.compile(r'\s*(?P<key>[A-Z_]+)(?:\{(?P<attr>[^}]+)\})?\s*'
                    r'(?P<op>==|!=|\+=|-=|:=|=)\s*"(?P<value>[^"]*)"\s*')
_MATCH_KEYS = {"ACTION", "SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "DRIVER", "DRIVERS", "ATTR", "ATTRS",
               "ENV"}
_ASSIGN_KEYS = {"GROUP", "MODE", "OWNER", "SYMLINK", "ENV", "ATTR", "TAG", "RUN"}


def parse_rules(text: str) -> list[list[dict[str, str]]]:
    """udev rules: one list of tokens per rule; asserts the grammar of udev(7)."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tokens = []
        for part in line.split(","):
            m = _TOKEN.fullmatch(part)
            assert m, f"line {n}: bad token {part!r}"
            t = m.groupdict()
            if t["op"] in ("==", "!="):
                assert t["key"] in _MATCH_KEYS, f"line {n}: {t['key']} cannot be matched"
            else:
                assert t["key"] in _ASSIGN_KEYS, f"line {n}: {t['key']} cannot be assigned"
            tokens.append(t)
        assert any(t["op"] in ("==", "!=") for t in tokens), f"line {n}: a rule with no match"
        rules.append(tokens)
    return rules


def match(rule: list[dict[str, str]], key: str, attr: str | None = None) -> str | None:
    for t in rule:
        if t["key"] == key and t["attr"] == attr and t["op"] == "==":
            return t["value"]
    return None


def assigned(rule: list[dict[str, str]], key: str, attr: str | None = None) -> str | None:
    for t in rule:
        if t["key"] == key and t["attr"] == attr and t["op"] in ("=", "+=", ":="):
            return t["value"]
    return None


@pytest.fixture(scope="module")
def rules() -> list[list[dict[str, str]]]:
    return parse_rules(RULES.read_text())


def test_touch_tty_rule(rules):
    touch = [r for r in rules if match(r, "ATTRS", "idVendor") == "0301"]
    assert len(touch) == 1
    r = touch[0]
    assert match(r, "ATTRS", "idProduct") == "2988"
    assert match(r, "SUBSYSTEM") == "tty" and match(r, "KERNEL").startswith("ttyACM")
    assert assigned(r, "GROUP") == "dialout" and assigned(r, "MODE") == "0660"


def test_serial_adapter_rules(rules):
    by_vendor = {match(r, "ATTRS", "idVendor"): r for r in rules if match(r, "SUBSYSTEM") == "tty"}
    for vendor in ("0403", "1a86"):  # FTDI, CH340
        r = by_vendor[vendor]
        assert match(r, "KERNEL").startswith("ttyUSB")
        assert assigned(r, "GROUP") == "dialout" and assigned(r, "MODE") == "0660"
    latency = [r for r in rules if assigned(r, "ATTR", "latency_timer") is not None]
    assert len(latency) == 1
    assert assigned(latency[0], "ATTR", "latency_timer") == "1"
    assert match(latency[0], "SUBSYSTEM") == "usb-serial" and match(latency[0], "DRIVER") == "ftdi_sio"


def test_cpu_latency_request_rule(rules):
    """The service (group reflexd) may write the CPU latency request that run.idle_poll holds."""
    latency = [r for r in rules if match(r, "KERNEL") == "cpu_dma_latency"]
    assert len(latency) == 1
    r = latency[0]
    assert match(r, "SUBSYSTEM") == "misc"
    assert assigned(r, "GROUP") == "reflexd" and assigned(r, "MODE") == "0660"


def test_rule_grammar_check_catches_mistakes():
    with pytest.raises(AssertionError):
        parse_rules('SUBSYSTEM=="tty", GROUP=="dialout"\n')  # a match on an assignment key
    with pytest.raises(AssertionError):
        parse_rules('SUBSYSTEM=="tty" GROUP="dialout"\n')  # missing comma
    with pytest.raises(AssertionError):
        parse_rules('GROUP="dialout"\n')  # matches every device


def test_udevadm_verify_where_it_exists(tmp_path):
    udevadm = shutil.which("udevadm")
    help_text = subprocess.run([udevadm, "--help"], capture_output=True, text=True).stdout if udevadm else ""
    if not re.search(r"^\s+verify\b", help_text, flags=re.M):
        # udevadm verify exists from systemd 253; the grammar tests above stand in.
        assert parse_rules(RULES.read_text())
        return
    p = subprocess.run([udevadm, "verify", str(RULES)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
