"""systemd/reflexd.example.toml against the configuration's dataclasses.

The example lists every section and key; each line's default is its value,
or, where the example sets a service's own value, the TOML value its comment
ends with ``(default: ...)``. Keys and defaults are read off the dataclasses
of :class:`~reflexd.daemon.config.root.Config`, so a key added to a component
and not to the example (or the other way round), or a default changed on one
side only, fails here.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from reflexd.daemon.config.root import Config, parse_config

EXAMPLE = Path(__file__).resolve().parents[2] / "systemd" / "reflexd.example.toml"
#: The environment the example is written for: the unit's RuntimeDirectory=reflexd.
SERVICE_ENV = {"RUNTIME_DIRECTORY": "/run/reflexd"}
_DEFAULT = re.compile(r"\(default: (.+)\)\s*$")


def example_lines(text: str) -> dict[tuple[str, str], str]:
    """``(section, key) -> default as TOML text`` of every ``key = value`` line."""
    out: dict[tuple[str, str], str] = {}
    section = None
    for line in text.splitlines():
        if m := re.match(r"\[(\w+)\]\s*(#.*)?$", line):
            section = m.group(1)
            continue
        if line.startswith("#") or not line.strip():
            continue
        m = re.match(r"(\w+)\s*=\s*(.*)$", line)
        assert m and section, f"unexpected line in the example: {line!r}"
        key, rest = m.groups()
        value_text = tomllib.loads(f"v = {rest}")["v"]  # the value, its comment dropped
        note = _DEFAULT.search(rest.split("#", 1)[1]) if "#" in rest else None
        out[(section, key)] = note.group(1) if note else _toml(value_text)
    return out


def _toml(v: Any) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(v)


def config_keys() -> dict[tuple[str, str], str]:
    """``(section, key) -> field`` of every key the configuration reads; a key
    with a centimetre spelling is listed by the spelling the example uses."""
    out = {}
    for sec in dataclasses.fields(Config):
        cls = sec.default_factory  # type: ignore[misc]
        cm = {v: k for k, v in getattr(cls, "CM_KEYS", {}).items()}
        for f in dataclasses.fields(cls):
            out[(sec.name, cm.get(f.name, f.name))] = f.name
    return out


@pytest.fixture
def service_env(monkeypatch):
    for k, v in SERVICE_ENV.items():
        monkeypatch.setenv(k, v)


def test_the_example_lists_every_key_and_only_known_keys():
    written = set(example_lines(EXAMPLE.read_text()))
    known = set(config_keys())
    assert not known - written, f"keys missing from the example: {sorted(known - written)}"
    assert not written - known, f"keys the configuration does not know: {sorted(written - known)}"


def test_every_default_in_the_example_is_the_configurations(service_env):
    defaults = Config()
    wrong = []
    for (sec, key), text in example_lines(EXAMPLE.read_text()).items():
        field = config_keys()[(sec, key)]
        got = getattr(getattr(parse_config(f"[{sec}]\n{key} = {text}\n"), sec), field)
        want = getattr(getattr(defaults, sec), field)
        if got != want:
            wrong.append(f"{sec}.{key}: example {text}, configuration {want!r}")
    assert not wrong, wrong


def test_the_checks_fail_on_a_stale_example(service_env):
    text = EXAMPLE.read_text()
    lines = example_lines(text)
    assert ("supervisor", "damping_nm_s_rad") in lines and ("run", "clock") in lines
    # a key the configuration does not know
    extra = example_lines(text.replace("[supervisor]\n", "[supervisor]\ndamping_nm_s = 0.01\n"))
    assert set(extra) - set(config_keys()) == {("supervisor", "damping_nm_s")}
    # a changed default, written plainly and in a comment
    changed = example_lines(text.replace("damping_nm_s_rad = 0.01", "damping_nm_s_rad = 0.02"))
    assert changed[("supervisor", "damping_nm_s_rad")] == "0.02"
    changed = example_lines(text.replace('(default: "lockstep")', '(default: "realtime")'))
    assert changed[("run", "clock")] == '"realtime"'


def test_the_example_writes_where_the_service_may_and_at_a_desk_under_the_users_state(monkeypatch, tmp_path):
    from reflexd.daemon.config.root import load_config
    from reflexd.daemon.config.values import user_runtime_dir

    # as the service: StateDirectory= and RuntimeDirectory= of the unit
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/reflexd")
    monkeypatch.setenv("RUNTIME_DIRECTORY", "/run/reflexd")
    run = load_config(EXAMPLE).run
    assert run.log == Path("/var/lib/reflexd/logs/run.mcap")
    assert run.skill == Path("/var/lib/reflexd/skill.json")
    assert run.socket == Path("/run/reflexd/reflexd.sock")
    # at a desk: nothing of the service's, the user's own state and runtime folders
    for k in ("STATE_DIRECTORY", "RUNTIME_DIRECTORY"):
        monkeypatch.delenv(k)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    run = load_config(EXAMPLE).run
    assert run.log == tmp_path / "state" / "reflexd" / "logs" / "run.mcap"
    assert run.skill == tmp_path / "state" / "reflexd" / "skill.json"
    assert run.socket == user_runtime_dir() / "reflexd.sock"
    # run.state_dir, when given, is the one the paths go under
    run = parse_config(f'[run]\nstate_dir = "{tmp_path}/mine"\nlog = "{{state_dir}}/a.mcap"\n').run
    assert run.log == tmp_path / "mine" / "a.mcap"


@pytest.mark.parametrize("text, key", [
    ('[run]\nlog = "logs/{state_dir}/a.mcap"\n', "run.log"),
    ('[run]\nlog = "{state_dir}a.mcap"\n', "run.log"),
    ('[run]\nstate_dir = "{state_dir}/x"\nlog = "{state_dir}/a.mcap"\n', "run.state_dir"),
])
def test_the_state_dir_prefix_only_begins_a_path(text, key):
    from reflexd.daemon.config.values import ConfigError

    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_config(text)
