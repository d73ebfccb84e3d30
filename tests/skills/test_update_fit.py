"""The pieces an incremental update rests on: prefix solves and truncation of the
incremental ridge, fit_reactive re-walking kept groups with the batch stopping
rule, and the skill file's learning-statistics section."""

from __future__ import annotations

import base64
import copy
import dataclasses
import json

import numpy as np
import pytest

from reflexd.skills.bls import make_group_from_seed
from reflexd.skills.reactive import ReactiveBasis, fit_reactive
from reflexd.skills.ridge import IncrementalRidge, ridge_solve
from reflexd.skills.skill import reaction_window
from reflexd.skills.skillfile import SkillFileError, dumps_skill, loads_skill
from reflexd.skills.zoh import ZohFilter

H = 1.0 / 2000


def _targets(sigma: np.ndarray, scale: float, extra: float = 0.0) -> np.ndarray:
    b = np.exp(-((sigma / 0.06) ** 2)) - np.exp(-(((sigma - 0.12) / 0.06) ** 2))
    T = np.zeros((3, sigma.shape[0], 4))
    T[0, :, 1] = scale * b
    T[1, :, 1] = -scale * b
    T[2, :, 2] = 1.5 * scale * b + extra * np.sin(40 * sigma)
    T[:, :, 3] = 100 * b
    return T


@pytest.fixture
def setting():
    sigma = np.arange(-0.3, 0.3, H)
    return sigma, ZohFilter(156.25, 25.0, H)


def test_prefix_weights_and_truncate_equal_a_batch_fit_of_the_prefix(rng):
    A0 = rng.standard_normal((200, 12))
    blocks = [rng.standard_normal((200, 5)) for _ in range(3)]
    Y = rng.standard_normal((200, 4))
    s = IncrementalRidge(A0, Y, 1e-3)
    for B in blocks:
        s.add_columns(B)
    for n in range(1, 5):
        A = np.hstack([A0, *blocks[:n - 1]])
        np.testing.assert_allclose(s.prefix_weights(n), ridge_solve(A, Y, 1e-3), rtol=1e-9, atol=1e-12)
    s.truncate(2)
    assert s.block_sizes == (12, 5)
    np.testing.assert_allclose(s.weights, ridge_solve(np.hstack([A0, blocks[0]]), Y, 1e-3),
                               rtol=1e-9, atol=1e-12)
    s.add_columns(blocks[2])  # continues from the truncated state
    np.testing.assert_allclose(s.weights, ridge_solve(np.hstack([A0, blocks[0], blocks[2]]), Y, 1e-3),
                               rtol=1e-9, atol=1e-12)
    for bad in (0, 4, 1.0, True):
        with pytest.raises(ValueError, match="n_blocks"):
            s.prefix_weights(bad)


@pytest.mark.parametrize("normalise", ["rbf", "paper"])
@pytest.mark.parametrize("first, second", [((40.0, 0.0), (40.0, 8.0)),   # more groups needed
                                           ((40.0, 8.0), (40.0, 0.0))])  # fewer: truncate
def test_kept_groups_give_the_batch_fit_of_the_new_targets(setting, normalise, first, second):
    sigma, zoh = setting
    kw = dict(max_groups=8, tol_m=1e-6, min_gain=0.02, seed=3)
    kept = ReactiveBasis(-0.3, 0.3, 8, normalise=normalise)
    fit_reactive(sigma, _targets(sigma, *first), kept, zoh, **kw)
    n_first = len(kept.groups)
    upd = fit_reactive(sigma, _targets(sigma, *second), kept, zoh, keep_groups=True, **kw)
    batch = fit_reactive(sigma, _targets(sigma, *second), ReactiveBasis(-0.3, 0.3, 8, normalise=normalise),
                         zoh, **kw)
    assert n_first != len(batch.basis.groups)  # the case is what its name says
    assert len(upd.basis.groups) == len(batch.basis.groups)
    for g, h in zip(upd.basis.groups, batch.basis.groups, strict=True):
        np.testing.assert_array_equal(g.W, h.W)
    scale = np.abs(batch.class_weights).max()
    assert np.abs(upd.class_weights - batch.class_weights).max() / scale < 1e-9
    assert [(p.groups, p.columns) for p in upd.curve] == [(p.groups, p.columns) for p in batch.curve]
    np.testing.assert_allclose([p.path_rmse_m for p in upd.curve],
                               [p.path_rmse_m for p in batch.curve], rtol=1e-9)


def test_batch_fit_unchanged_by_a_basis_that_had_groups(setting):
    """keep_groups=False starts from no group, whatever the basis held."""
    sigma, zoh = setting
    b = ReactiveBasis(-0.3, 0.3, 8)
    b.groups.append(make_group_from_seed(99, 8, 10))
    a = fit_reactive(sigma, _targets(sigma, 40.0), b, zoh, max_groups=3, tol_m=0.0)
    c = fit_reactive(sigma, _targets(sigma, 40.0), ReactiveBasis(-0.3, 0.3, 8), zoh, max_groups=3, tol_m=0.0)
    np.testing.assert_array_equal(a.class_weights, c.class_weights)


def test_reaction_window_is_a_function_of_mins_and_maxes():
    lo, hi = reaction_window((-0.2, 0.1), (-0.5, 0.5))
    assert lo < -0.2 and hi > 0.1
    assert reaction_window((-0.2, 0.1), (-0.21, 0.5))[0] == -0.21  # clamped by the data


# -- the skill file's section ---------------------------------------------------------


def test_learning_statistics_round_trip(learned_skill):
    st = learned_skill.learning
    assert st is not None and st.window() == (learned_skill.basis.sigma_lo, learned_skill.basis.sigma_hi)
    assert [c.name for c in st.classes] == learned_skill.class_names
    assert st.reactive_count == sum(c.count for c in st.classes) == 36
    text = dumps_skill(learned_skill)
    back = loads_skill(text)
    assert dumps_skill(back) == text
    assert back.learning.config == st.config
    for a, b in zip(back.learning.classes, st.classes, strict=True):
        np.testing.assert_array_equal(a.target_sum, b.target_sum)


def test_a_file_without_the_section_loads_runs_and_round_trips(learned_skill):
    from reflexd.skills.generalize import generalize

    d = json.loads(dumps_skill(learned_skill))
    del d["learning_statistics"]
    text = json.dumps(d, indent=1, sort_keys=True) + "\n"
    old = loads_skill(text)
    assert old.learning is None
    assert dumps_skill(old) == text
    generalize(old, [0.04, 0.06, 0.0], [0.18, 0.04, 0.0], [0.10, 0.05, 0.04], 0.9)


@pytest.mark.parametrize("edit, field", [
    (lambda s: s.pop("grid_step"), "learning_statistics.grid_step"),
    (lambda s: s["classes"][0].__setitem__("target_sum_b64", "AAAAAAAAAAA="),
     "learning_statistics.classes[0].target_sum_b64"),
    (lambda s: s["classes"][0].__setitem__("target_sum_b64", "not base64!"),
     "learning_statistics.classes[0].target_sum_b64"),
    (lambda s: s["classes"][0].__setitem__(
        "target_sum_b64", base64.b64encode(np.full(
            len(base64.b64decode(s["classes"][0]["target_sum_b64"])) // 8, np.nan).tobytes()).decode()),
     "learning_statistics.classes[0].target_sum_b64"),
    (lambda s: s["classes"][1].__setitem__("count", 0), "learning_statistics.classes[1].count"),
    (lambda s: s["classes"].reverse(), "learning_statistics.classes"),
    (lambda s: s.__setitem__("reactive_count", 35), "learning_statistics.reactive_count"),
    (lambda s: s["span"].__setitem__(0, s["span"][0] - 0.01), "learning_statistics.span"),
    (lambda s: s["config"].__setitem__("colour", 1), "learning_statistics.config.colour"),
    (lambda s: s["config"].pop("seed"), "learning_statistics.config.seed"),
    (lambda s: s["config"].__setitem__("max_groups", 2.5), "learning_statistics.config.max_groups"),
    (lambda s: s.__setitem__("classes", {}), "learning_statistics.classes"),
    (lambda s: s.__setitem__("extent", [0.0]), "learning_statistics.extent"),
])
def test_a_malformed_section_is_refused_naming_the_field(learned_skill, edit, field):
    d = json.loads(dumps_skill(learned_skill))
    edit(d["learning_statistics"])
    with pytest.raises(SkillFileError) as e:
        loads_skill(json.dumps(d))
    assert e.value.field == field, str(e.value)


def test_update_points_of_the_curve_round_trip(learned_skill):
    s = copy.copy(learned_skill)
    s.curve = list(s.curve) + [dataclasses.replace(p, update=1) for p in s.curve]
    back = loads_skill(dumps_skill(s))
    assert [p.update for p in back.curve] == [p.update for p in s.curve]
