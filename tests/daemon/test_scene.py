"""The run log's 3D scene: Foxglove's transforms and scene entities, made by the writer.

A short simulated run's log holds the scene's channels with Foxglove's schema names,
every message valid against its schema, the tool frame where the Touch's forward
kinematics put it, the obstacle box where the task put it; the builder repeats the
arm and the task in every new file.
"""

from __future__ import annotations

import json
import math

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.config.root import Config
from reflexd.daemon.loop.runner import Runner
from reflexd.daemon.runlog.scene import (
    FRAMES,
    SCENE_TOPICS,
    TASK_ATTACHMENT,
    TF_PERIOD_NS,
    SceneBuilder,
    SceneGeometry,
    task_document,
)
from reflexd.drivers.touch.model import TouchModel
from reflexd.skills.skillfile import save_skill

SCHEMA_NAMES = {"/tf": "foxglove.FrameTransforms", "/scene/arm": "foxglove.SceneUpdate",
                "/scene/task": "foxglove.SceneUpdate", "/scene/path": "foxglove.SceneUpdate"}


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, learned_skill):
    d = tmp_path_factory.mktemp("scene")
    skill = d / "skill.json"
    save_skill(learned_skill, skill)
    log = d / "run.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(skill), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward", "run.log": str(log)})
    result = Runner(cfg, serve_socket=False).run()
    assert result.reason == "task done"
    return log


def read(path):
    schemas, msgs = {}, {}
    with open(path, "rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            schemas[ch.topic] = (schema.name, schema.encoding, json.loads(schema.data), ch.message_encoding)
            msgs.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
    return schemas, msgs


def rotate(q, v):
    """Vector v rotated by the unit quaternion q = (x, y, z, w)."""
    x, y, z, w = q
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def compose(a, b):
    """Quaternion product a * b, (x, y, z, w)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def tool_in_board(tf_msg):
    """The tool frame's origin in the board frame, composing the chain board -> ... -> tool."""
    by_child = {t["child_frame_id"]: t for t in tf_msg["transforms"]}
    p, q = np.zeros(3), (0.0, 0.0, 0.0, 1.0)
    for child in FRAMES[1:]:
        t = by_child[child]
        tr, rot = t["translation"], t["rotation"]
        p = p + rotate(q, [tr["x"], tr["y"], tr["z"]])
        q = compose(q, (rot["x"], rot["y"], rot["z"], rot["w"]))
    return p


def test_the_scene_channels_carry_foxglove_schemas_and_valid_messages(run_log):
    schemas, msgs = read(run_log)
    for topic, name in SCHEMA_NAMES.items():
        sname, senc, schema, menc = schemas[topic]
        assert (sname, senc, menc) == (name, "jsonschema", "json")
        jsonschema.Draft202012Validator.check_schema(schema)
        validator = jsonschema.Draft202012Validator(schema)
        for _, m in msgs[topic]:
            validator.validate(m)
    # a schema that fails a wrong message: the check can fail
    bad = {"transforms": [{**msgs["/tf"][0][1]["transforms"][0], "child_frame_id": 3}]}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schemas["/tf"][2])
    assert len(msgs["/scene/arm"]) == 1 and len(msgs["/scene/task"]) == 1
    # 50 Hz of log time, as decided on the stamps
    n_arm = len(msgs["/arm/state"])
    assert len(msgs["/tf"]) == pytest.approx(n_arm / (TF_PERIOD_NS / 1e6), abs=2)
    assert {t["child_frame_id"] for t in msgs["/tf"][0][1]["transforms"]} == set(FRAMES[1:])


def test_the_tool_frame_is_the_forward_kinematics_of_the_logged_angles(run_log):
    _, msgs = read(run_log)
    model = TouchModel()
    q_at = {t: m["q_rad"] for t, m in msgs["/arm/state"]}
    assert len(msgs["/tf"]) > 50
    worst = 0.0
    for t, m in msgs["/tf"]:
        p_fk = model.fk(np.array(q_at[t]))
        worst = max(worst, float(np.abs(tool_in_board(m) - p_fk).max()))
    assert worst < 1e-9
    # and the path so far ends where the tool is (5 decimals: 10 um)
    t_last, last = msgs["/scene/path"][-1]
    pts = last["entities"][0]["lines"][0]["points"]
    assert len(pts) > 20
    arm_p = dict((t, m["p_board_tool_m"]) for t, m in msgs["/arm/state"])[t_last]
    assert [pts[-1][k] for k in "xyz"] == pytest.approx(arm_p, abs=6e-6)


def test_the_obstacle_box_and_the_planned_path_are_where_the_task_put_them(run_log):
    _, msgs = read(run_log)
    _, task = msgs["/scene/task"][0]
    ents = {e["id"]: e for e in task["entities"]}
    (box,) = ents["obstacles"]["cubes"]
    assert ents["obstacles"]["frame_id"] == "board"
    c, s = box["pose"]["position"], box["size"]
    assert (c["x"], c["y"], c["z"]) == pytest.approx((0.10, 0.05, 0.02), abs=1e-12)
    assert (s["x"], s["y"], s["z"]) == pytest.approx((0.02, 0.02, 0.04), abs=1e-12)
    path = ents["planned_path"]["lines"][0]["points"]
    assert [path[0][k] for k in "xyz"] == pytest.approx((0.04, 0.06, 0.005), abs=1e-6)
    assert [path[-1][k] for k in "xyz"] == pytest.approx((0.18, 0.04, 0.005), abs=1e-3)
    # the path goes round the obstacle's footprint or over it
    far = [math.hypot(p["x"] - 0.10, p["y"] - 0.05) > 0.01 or p["z"] > 0.04 for p in path]
    assert all(far)
    board = ents["board"]["cubes"][0]
    assert board["size"]["x"] > 0.1 and board["size"]["z"] < 0.01


def _arm_record(stamp_ns, q, p=(0.0, 0.0, 0.0)):
    from reflexd.daemon.runlog.records import ARM_STATE, K_ARM_STATE

    return ARM_STATE.pack(K_ARM_STATE, ARM_STATE.size - 5, stamp_ns, *q, 0, 0, 0, 0, 0, 0, 0, *p)


def test_every_new_file_repeats_the_arm_and_the_task():
    b = SceneBuilder(SceneGeometry.from_model(TouchModel()))
    doc = task_document((0.21, 0.13), 0.02, (0.04, 0.06, 0.005), (0.18, 0.04, 0.005), (0.1, 0.05, 0.04),
                        [(0.04, 0.06, 0.005), (0.1, 0.02, 0.01), (0.18, 0.04, 0.005)])
    first = b.task(0, doc)
    assert [t for t, _, _ in first] == [SCENE_TOPICS.index("/scene/task"), SCENE_TOPICS.index("/scene/path")]
    topics = lambda out: [SCENE_TOPICS[t] for t, _, _ in out]  # noqa: E731
    assert topics(b.arm_record(_arm_record(0, (0.1, 0.5, 0.2)), 0)) == ["/scene/arm", "/tf", "/scene/path"]
    assert b.next_ns == TF_PERIOD_NS
    assert topics(b.arm_record(_arm_record(TF_PERIOD_NS, (0.1, 0.5, 0.2)), 0)) == ["/tf"]
    b.new_file()  # a rotation: the next arm state draws the arm and the task again
    out = b.arm_record(_arm_record(TF_PERIOD_NS + 1, (0.1, 0.5, 0.2)), 0)
    assert topics(out) == ["/scene/arm", "/scene/task", "/tf"]
    assert out[1][2] == first[0][2]
    with pytest.raises(ValueError, match=TASK_ATTACHMENT):
        b.task(5, b'{"board_size_m": 1}')


def test_a_log_without_scene_geometry_has_no_scene_channels(tmp_path):
    from reflexd.daemon.runlog.logger import Logger

    with Logger.start(tmp_path / "plain.mcap", "", {}, {}) as lg:
        lg.attach("notes.txt", b"x")
    with open(tmp_path / "plain.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic for c in summary.channels.values()}
    assert topics.isdisjoint(SCHEMA_NAMES)


def test_the_documentation_renders_the_logged_scene(run_log, tmp_path):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "render_scene.py"
    spec = importlib.util.spec_from_file_location("render_scene", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "scene.png"
    assert mod.main([str(run_log), str(out), "--poses", "2"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_obstacle_announced_during_the_task_joins_the_scene(tmp_path, learned_skill):
    from reflexd.daemon.loop.react import ScriptedObstacle
    from reflexd.daemon.loop.runner import TaskScript

    skill = tmp_path / "skill.json"
    save_skill(learned_skill, skill)
    log = tmp_path / "run.mcap"
    obstacle = (0.135, 0.0475, 0.04)  # 65 % along the paper's start -> goal line
    cfg = Config().with_overrides(**{
        "run.skill": str(skill), "run.emg": "none", "run.log": str(log), "task.start_cm": (4.0, 6.0, 0.5),
        "task.goal_cm": (18.0, 4.0, 0.5), "sim.obstacles_m": [list(obstacle)]})
    script = TaskScript([ScriptedObstacle(300, obstacle, 0.9, 400)])
    result = Runner(cfg, serve_socket=False, script=script).run()
    assert result.reason == "task done"
    _, msgs = read(log)
    tasks = msgs["/scene/task"]
    assert len(tasks) == 2
    first, second = ({e["id"]: e for e in m["entities"]} for _, m in tasks)
    assert first["announced_obstacles"]["cubes"] == []
    (box,) = second["announced_obstacles"]["cubes"]
    c = box["pose"]["position"]
    assert (c["x"], c["y"], c["z"]) == pytest.approx((0.135, 0.0475, 0.02), abs=1e-12)
    announced = [t for t, m in msgs["/events"] if m["reason"] == "obstacle announced"]
    assert tasks[1][0] == announced[0]
    # the simulation's own cube is drawn from the start
    (sim_box,) = first["obstacles"]["cubes"]
    assert sim_box["pose"]["position"]["x"] == pytest.approx(0.135)
