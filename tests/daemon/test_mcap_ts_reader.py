"""An independent reader: the TypeScript MCAP library (what Foxglove's readers build on)
reads a short run log, parses every JSON schema and decodes every message with
JSON.parse (``scripts/check_mcap_ts``).

Needs ``node`` and the package installed (``npm ci --prefix scripts/check_mcap_ts``).
Without them the tests skip, unless ``REFLEXD_REQUIRE_NODE=1`` (as ``.ci/run`` sets):
then they fail, so that CI cannot pass without having run the check.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop.runner import Runner
from reflexd.skills.skillfile import save_skill

CHECK_DIR = Path(__file__).resolve().parents[2] / "scripts" / "check_mcap_ts"
SCRIPT = CHECK_DIR / "check.mjs"


def _node() -> str:
    """The node binary, with the checker's packages installed; else skip or fail."""
    node = shutil.which("node")
    missing = []
    if node is None:
        missing.append("node is not on PATH")
    for pkg in ("@mcap/core", "fzstd"):
        if not (CHECK_DIR / "node_modules" / pkg / "package.json").is_file():
            missing.append(f"{pkg} is not installed (npm ci --prefix {CHECK_DIR})")
    if missing:
        why = "; ".join(missing)
        if os.environ.get("REFLEXD_REQUIRE_NODE") == "1":
            pytest.fail(f"REFLEXD_REQUIRE_NODE=1 but {why}")
        pytest.skip(why)
    assert node is not None
    return node


def check(node: str, *files: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([node, str(SCRIPT), *map(str, files)], capture_output=True, text=True, timeout=120,
                          check=False)


@pytest.fixture(scope="module")
def node() -> str:
    return _node()


@pytest.fixture(scope="module")
def run_log(node, tmp_path_factory, learned_skill):
    d = tmp_path_factory.mktemp("ts")
    skill = d / "skill.json"
    save_skill(learned_skill, skill)
    log = d / "run.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(skill), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward", "run.log": str(log),
        "run.duration_s": 1.0})
    Runner(cfg, serve_socket=False).run()
    return log


def test_the_typescript_reader_decodes_every_message_of_a_run_log(node, run_log):
    res = check(node, run_log)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    want: Counter[str] = Counter()
    with open(run_log, "rb") as f:
        reader = make_reader(f)
        for _, ch, _ in reader.iter_messages():
            want[ch.topic] += 1
        summary = reader.get_summary()
    assert summary is not None
    assert got["perTopic"] == dict(want)
    assert got["schemas"] == len(summary.schemas) and got["channels"] == len(summary.channels)
    assert {"/tf", "/scene/arm", "/scene/task", "/scene/path", "/arm/state"} <= set(got["perTopic"])


def _mcap(path: Path, schema: bytes, data: bytes) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("t.T", "jsonschema", schema)
        cid = w.register_channel("/t", "json", sid)
        w.add_message(cid, 1, b'{"x":1.0}', 1)
        w.add_message(cid, 2, data, 2)
        w.finish()
    return path


def test_the_check_fails_on_a_message_javascript_cannot_parse(node, tmp_path):
    schema = b'{"type":"object","properties":{"x":{"type":"number"}}}'
    assert check(node, _mcap(tmp_path / "ok.mcap", schema, b'{"x":2.0}')).returncode == 0
    res = check(node, _mcap(tmp_path / "nan.mcap", schema, b'{"x":NaN}'))
    assert res.returncode == 1 and "/t message 0 at 2 does not parse" in res.stderr
    res = check(node, _mcap(tmp_path / "schema.mcap", b'{"type":"object",', b'{"x":2.0}'))
    assert res.returncode == 1 and "schema t.T does not parse" in res.stderr
