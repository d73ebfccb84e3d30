"""The skill file: exact round trip and clear rejection of bad files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reflexd.skills.generalize import generalize
from reflexd.skills.skillfile import (
    SkillFileError,
    dumps_skill,
    load_skill,
    save_skill,
    skill_from_dict,
    skill_hash,
    skill_to_dict,
)


def test_round_trip_is_exact(learned_skill, tmp_path):
    p = save_skill(learned_skill, tmp_path / "skill.json")
    back = load_skill(p)
    assert dumps_skill(back) == p.read_text()
    assert skill_hash(back) == skill_hash(learned_skill)
    np.testing.assert_array_equal(back.class_weights, learned_skill.class_weights)
    np.testing.assert_array_equal(back.ordinary.weights, learned_skill.ordinary.weights)
    for a, b in zip(back.basis.groups, learned_skill.basis.groups, strict=True):
        np.testing.assert_array_equal(a.W, b.W)
        np.testing.assert_array_equal(a.beta, b.beta)
    args = ([0.04, 0.06, 0.0], [0.18, 0.04, 0.0], [0.10, 0.05, 0.04], 0.9)
    np.testing.assert_array_equal(generalize(back, *args).x, generalize(learned_skill, *args).x)


def test_save_is_atomic_and_leaves_no_temporary(learned_skill, tmp_path):
    p = save_skill(learned_skill, tmp_path / "s.json")
    assert [q.name for q in tmp_path.iterdir()] == ["s.json"]
    assert json.loads(p.read_text())["format"] == "reflexd.skill"


def _mutate(d, path, value):
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value


@pytest.mark.parametrize("path, value, field, reason", [
    (("format",), "something.else", "format", "not a reflexd skill"),
    (("version",), 99, "version", "not supported"),
    (("ordinary", "weights"), KeyError, "ordinary.weights", "missing"),
    (("ordinary", "weights"), [[1.0, 2.0, 3.0]], "ordinary.weights", "shape"),
    (("ordinary", "K"), "stiff", "ordinary.K", "number"),
    (("ordinary", "duration_s"), -1.0, "ordinary.duration_s", "> 0"),
    (("stiffness", "start"), [1.0, 2.0], "stiffness.start", "shape"),
    (("reactive", "classes", 3, "weights"), [[0.0] * 4] * 3, "reactive.classes[3].weights", "shape"),
    (("reactive", "classes", 0, "name"), 7, "reactive.classes[0].name", "string"),
    (("reactive", "basis", "normalise"), "tanh", "reactive.basis", "normalise"),
    (("reactive", "ranks"), [1, 2], "reactive.ranks", "4 integers"),
    (("ranges", "height"), [0.02], "ranges.height", "shape"),
    (("rules",), {"centres": []}, "rules", ""),
    (("emg",), [], "emg", "object"),
])
def test_bad_files_are_rejected_naming_the_field(learned_skill, path, value, field, reason):
    d = json.loads(dumps_skill(learned_skill))
    _mutate(d, path, value)
    with pytest.raises(SkillFileError) as e:
        skill_from_dict(d, "bad.json")
    assert e.value.field.startswith(field)
    assert reason in str(e.value)
    assert "bad.json" in str(e.value)


def test_non_finite_numbers_are_rejected(learned_skill, tmp_path):
    d = skill_to_dict(learned_skill)
    d["ordinary"]["weights"][3][1] = float("nan")
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(d))  # json writes NaN as a bare token
    with pytest.raises(SkillFileError, match="ordinary.weights: contains NaN"):
        load_skill(p)


def test_unreadable_files(tmp_path):
    with pytest.raises(SkillFileError, match="no such file"):
        load_skill(tmp_path / "missing.json")
    p = tmp_path / "broken.json"
    p.write_text('{"format": "reflexd.skill", ')
    with pytest.raises(SkillFileError, match="not valid JSON"):
        load_skill(p)
    p.write_text("[1, 2, 3]")
    with pytest.raises(SkillFileError, match="expected an object"):
        load_skill(p)
