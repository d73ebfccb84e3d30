"""The skill file: versioned JSON holding everything a skill needs.

Layout (version 1)::

    {"format": "reflexd.skill", "version": 1,
     "ordinary":  DMP (position, task frame),     "stiffness": DMP (1-D, absolute),
     "reactive":  {"basis": ReactiveBasis, "classes": [{"name", "weights", "duration_ratio"}],
                   "ranks": [...], "style_coefficients": [...]},
     "rules": RuleBase, "ranges": {input: [lo, hi]}, "board_size_m": [x, y],
     "obstacle_size_m": s, "strategy_map": {direction: value},
     "learning_curve": [{"groups", "columns", "forcing_rel_rmse", "path_rmse_m"[, "update"]}],
     "emg": {...}, "provenance": {...}[, "learning_statistics": {...}]}

where a DMP is ``{"n_basis", "K", "D", "gamma", "scaling", "overlap", "ridge",
"sg_window_s", "tail", "weights" (n_basis x d), "duration_s", "dt_s", "start", "goal"}``.

``learning_statistics`` (:class:`reflexd.skills.skill.LearningStatistics`) is
what ``reflexd learn --update`` continues from::

    {"config": {every LearnConfig field}, "grid_step": h, "span": [lo, hi],
     "extent": [lo, hi], "classes": [{"name", "count", "target_sum_b64" (N x 4),
     "input_sum" (3), "duration_sum_s", "lateral_sum_m"}], "reaction_reach_m",
     "obstacle_size_sum_m", "reactive_count"}

``target_sum_b64`` is the (N, 4) array of sums as base64 of its float64
values, little-endian, row by row: exact like the rest, and the bulk of the
section (N is about 1100 for the synthetic Table I skill: 12 classes of 4400
numbers) in 11 bytes a number instead of the 26 of an indented JSON list,
which matters because a run's log carries the skill file.

It is optional: a file without it (an earlier reflexd's) loads and runs, and
only an update refuses it. When present it is checked like the rest, and
against the rest: its classes are the skill's, in order; its window (from
``span`` and ``extent``) is the reactive basis's; ``target_sum_b64`` has one row
per point of the sigma grid that window and ``grid_step`` give; the counts
add up to ``reactive_count``. A learning-curve point's ``update`` is written
only when it is not 0 (a batch learn's points), so older files round-trip.

Floats are written with Python's shortest round-trip repr, so save -> load ->
save is byte-identical and every array comes back bit for bit. Loading checks
the format, the version, every field's type and every array's shape, and
raises :class:`SkillFileError` naming the field (``reactive.classes[3].weights:
expected shape (132, 4), got (131, 4)``). The text is decoded with a bounded
nesting depth (:data:`MAX_JSON_DEPTH`, far above a skill's own, 5): a file
nested deeper is refused naming the depth before the decoder could recurse
into a RecursionError.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import hashlib
import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.skills.bls import EnhancementGroup
from reflexd.skills.dmp import DMP
from reflexd.skills.fuzzy import RuleBase
from reflexd.skills.reactive import LearningCurvePoint, ReactiveBasis
from reflexd.skills.skill import ClassStatistics, LearnConfig, LearningStatistics, Skill

__all__ = ["SkillFileError", "FORMAT", "VERSION", "MAX_JSON_DEPTH", "skill_to_dict", "skill_from_dict",
           "save_skill", "load_skill", "loads_skill", "dumps_skill", "skill_hash"]

FORMAT = "reflexd.skill"
VERSION = 1
#: The deepest nesting of arrays and objects a skill file may have.
MAX_JSON_DEPTH = 64
# a JSON string, escapes included (unrolled: linear, no backtracking)
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_OPEN = np.zeros(256, dtype=np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


class SkillFileError(ValueError):
    """A skill file that cannot be loaded; ``field`` names the offending field."""

    def __init__(self, field: str, reason: str, path: str | None = None) -> None:
        self.field = field
        self.reason = reason
        self.path = path
        where = f"{path}: " if path else ""
        super().__init__(f"{where}{field}: {reason}")


# ---------------------------------------------------------------------------
# writing


def _arr(a: np.ndarray) -> Any:
    return np.asarray(a, dtype=float).tolist()


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8").tobytes()).decode("ascii")


def _dmp_to_dict(d: DMP) -> dict:
    assert d.weights is not None and d.start is not None and d.goal is not None
    return {
        "n_basis": d.n_basis, "K": d.K, "D": d.D, "gamma": d.gamma, "scaling": d.scaling,
        "overlap": d.overlap, "ridge": d.ridge, "sg_window_s": d.sg_window_s, "tail": d.tail,
        "weights": _arr(d.weights), "duration_s": d.duration_s, "dt_s": d.dt_s,
        "start": _arr(d.start), "goal": _arr(d.goal),
    }


def skill_to_dict(s: Skill) -> dict:
    """The JSON-able dict of a skill (module docstring)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "ordinary": _dmp_to_dict(s.ordinary),
        "stiffness": _dmp_to_dict(s.stiffness),
        "reactive": {
            "basis": s.basis.to_dict(),
            "classes": [
                {"name": n, "weights": _arr(s.class_weights[k]),
                 "duration_ratio": float(s.duration_ratio[k])}
                for k, n in enumerate(s.class_names)
            ],
            "ranks": [int(r) for r in s.ranks],
            "style_coefficients": [_arr(c) for c in s.style_coefficients],
        },
        "rules": s.rules.to_dict(),
        "ranges": {k: [float(v[0]), float(v[1])] for k, v in s.ranges.items()},
        "board_size_m": [float(s.board_size_m[0]), float(s.board_size_m[1])],
        "obstacle_size_m": float(s.obstacle_size_m),
        "strategy_map": {k: float(v) for k, v in s.strategy_map.items()},
        "learning_curve": [
            {"groups": p.groups, "columns": p.columns, "forcing_rel_rmse": p.forcing_rel_rmse,
             "path_rmse_m": p.path_rmse_m} | ({"update": p.update} if p.update else {})
            for p in s.curve
        ],
        "emg": s.emg,
        "provenance": s.provenance,
    } | ({} if s.learning is None else {"learning_statistics": _stats_to_dict(s.learning)})


def _stats_to_dict(st: LearningStatistics) -> dict:
    cfg = dataclasses.asdict(st.config)
    cfg["board_size_m"] = [float(v) for v in st.config.board_size_m]
    return {
        "config": cfg,
        "grid_step": float(st.grid_step),
        "span": [float(st.span[0]), float(st.span[1])],
        "extent": [float(st.extent[0]), float(st.extent[1])],
        "classes": [{"name": c.name, "count": int(c.count), "target_sum_b64": _b64(c.target_sum),
                     "input_sum": _arr(c.input_sum), "duration_sum_s": float(c.duration_sum_s),
                     "lateral_sum_m": float(c.lateral_sum_m)} for c in st.classes],
        "reaction_reach_m": float(st.reaction_reach_m),
        "obstacle_size_sum_m": float(st.obstacle_size_sum_m),
        "reactive_count": int(st.reactive_count),
    }


def dumps_skill(s: Skill) -> str:
    """Canonical JSON text of a skill (sorted keys, 1-space indent, newline at end)."""
    return json.dumps(skill_to_dict(s), indent=1, sort_keys=True, allow_nan=False) + "\n"


def skill_hash(s: Skill) -> str:
    """SHA-256 of the canonical JSON text (identifies a skill in logs)."""
    return hashlib.sha256(dumps_skill(s).encode()).hexdigest()


def save_skill(s: Skill, path: str | Path) -> Path:
    """Write the skill file atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps_skill(s))
    tmp.replace(path)
    return path


# ---------------------------------------------------------------------------
# reading


class _Reader:
    def __init__(self, path: str | None) -> None:
        self.path = path

    def fail(self, field: str, reason: str) -> SkillFileError:
        return SkillFileError(field, reason, self.path)

    def get(self, d: Any, key: str, where: str) -> Any:
        if not isinstance(d, dict):
            raise self.fail(where or "<top>", f"expected an object, got {type(d).__name__}")
        if key not in d:
            raise self.fail(f"{where}.{key}" if where else key, "missing")
        return d[key]

    def number(self, d: Any, key: str, where: str, *, positive: bool = False,
               integer: bool = False) -> float:
        v = self.get(d, key, where)
        name = f"{where}.{key}" if where else key
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(name, f"expected a number, got {type(v).__name__}")
        if not math.isfinite(v):
            raise self.fail(name, "must be finite")
        if integer and not (isinstance(v, int) or float(v).is_integer()):
            raise self.fail(name, f"expected an integer, got {v}")
        if positive and v <= 0:
            raise self.fail(name, f"must be > 0, got {v}")
        return int(v) if integer else float(v)

    def string(self, d: Any, key: str, where: str, *, nullable: bool = False) -> str | None:
        v = self.get(d, key, where)
        if v is None and nullable:
            return None
        if not isinstance(v, str):
            raise self.fail(f"{where}.{key}" if where else key,
                            f"expected a string, got {type(v).__name__}")
        return v

    def array(self, v: Any, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(name, "expected a numeric array") from None
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
            want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
            raise self.fail(name, f"expected shape {want}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise self.fail(name, "contains NaN or inf")
        return a

    def b64_array(self, d: Any, key: str, where: str, shape: tuple[int, int]) -> np.ndarray:
        """A float64 array stored as base64 (:func:`_b64`) of exactly ``shape``."""
        name = f"{where}.{key}"
        text = self.string(d, key, where)
        try:
            raw = base64.b64decode(text.encode("ascii"), validate=True)
        except (binascii.Error, UnicodeEncodeError):
            raise self.fail(name, "not base64 text") from None
        want = shape[0] * shape[1] * 8
        if len(raw) != want:
            raise self.fail(name, f"expected {shape[0]} x {shape[1]} float64 values ({want} bytes), "
                                  f"got {len(raw)} bytes")
        a = np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)
        if not np.all(np.isfinite(a)):
            raise self.fail(name, "contains NaN or inf")
        return a

    def dmp(self, d: Any, where: str, dim: int | None) -> DMP:
        if not isinstance(d, dict):
            raise self.fail(where, f"expected an object, got {type(d).__name__}")
        n = self.number(d, "n_basis", where, positive=True, integer=True)
        scaling = self.string(d, "scaling", where, nullable=True)
        params = dict(K=self.number(d, "K", where, positive=True), D=self.number(d, "D", where),
                      gamma=self.number(d, "gamma", where, positive=True), scaling=scaling,
                      overlap=self.number(d, "overlap", where, positive=True),
                      ridge=self.number(d, "ridge", where),
                      sg_window_s=self.number(d, "sg_window_s", where, positive=True),
                      tail=self.number(d, "tail", where, positive=True))
        try:
            m = DMP(int(n), **params)
        except ValueError as e:
            raise self.fail(where, str(e)) from None
        m.weights = self.array(self.get(d, "weights", where), f"{where}.weights", (int(n), dim))
        dd = m.weights.shape[1]
        m.duration_s = self.number(d, "duration_s", where, positive=True)
        m.dt_s = self.number(d, "dt_s", where, positive=True)
        m.start = self.array(self.get(d, "start", where), f"{where}.start", (dd,))
        m.goal = self.array(self.get(d, "goal", where), f"{where}.goal", (dd,))
        return m


    def statistics(self, d: Any, names: list[str], basis: ReactiveBasis) -> LearningStatistics:
        w = "learning_statistics"
        if not isinstance(d, dict):
            raise self.fail(w, f"expected an object, got {type(d).__name__}")
        cfg = self.learn_config(self.get(d, "config", w), f"{w}.config")
        h = self.number(d, "grid_step", w, positive=True)
        span = self.array(self.get(d, "span", w), f"{w}.span", (2,))
        extent = self.array(self.get(d, "extent", w), f"{w}.extent", (2,))
        if not (extent[0] <= span[0] < span[1] <= extent[1]):
            raise self.fail(f"{w}.span", f"expected extent[0] <= span[0] < span[1] <= extent[1], "
                                         f"got span {span.tolist()}, extent {extent.tolist()}")
        st = LearningStatistics(cfg, h, (float(span[0]), float(span[1])),
                                (float(extent[0]), float(extent[1])), [], 0.0, 0.0, 0)
        if st.window() != (basis.sigma_lo, basis.sigma_hi):
            raise self.fail(f"{w}.span", f"its window {list(st.window())} is not the reactive basis's "
                                         f"[{basis.sigma_lo}, {basis.sigma_hi}]")
        n = st.sigma().shape[0]
        classes_raw = self.get(d, "classes", w)
        if not isinstance(classes_raw, list) or [c.get("name") if isinstance(c, dict) else None
                                                 for c in classes_raw] != names:
            raise self.fail(f"{w}.classes", f"expected one entry per class {names}, in that order")
        for k, c in enumerate(classes_raw):
            wk = f"{w}.classes[{k}]"
            st.classes.append(ClassStatistics(
                names[k], int(self.number(c, "count", wk, positive=True, integer=True)),
                self.b64_array(c, "target_sum_b64", wk, (n, 4)),
                self.array(self.get(c, "input_sum", wk), f"{wk}.input_sum", (3,)),
                self.number(c, "duration_sum_s", wk, positive=True),
                self.number(c, "lateral_sum_m", wk)))
        st.reaction_reach_m = self.number(d, "reaction_reach_m", w)
        st.obstacle_size_sum_m = self.number(d, "obstacle_size_sum_m", w, positive=True)
        st.reactive_count = int(self.number(d, "reactive_count", w, positive=True, integer=True))
        if st.reactive_count != sum(c.count for c in st.classes):
            raise self.fail(f"{w}.reactive_count", f"{st.reactive_count} is not the sum of the "
                                                   f"classes' counts ({sum(c.count for c in st.classes)})")
        return st

    def learn_config(self, d: Any, w: str) -> LearnConfig:
        if not isinstance(d, dict):
            raise self.fail(w, f"expected an object, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(LearnConfig)}
        for key in d:
            if key not in fields:
                raise self.fail(f"{w}.{key}", f"unknown key (known: {sorted(fields)})")
        kw: dict[str, Any] = {}
        for name, f in fields.items():
            default = f.default
            if name == "board_size_m":
                v = self.array(self.get(d, name, w), f"{w}.{name}", (2,))
                kw[name] = (float(v[0]), float(v[1]))
            elif name == "normalise":
                kw[name] = self.string(d, name, w)
            elif name == "rank":
                kw[name] = (None if self.get(d, name, w) is None
                            else int(self.number(d, name, w, positive=True, integer=True)))
            else:
                kw[name] = self.number(d, name, w, integer=isinstance(default, int))
        return LearnConfig(**kw)


def skill_from_dict(d: Any, path: str | None = None) -> Skill:
    """Rebuild a skill from its dict; raises :class:`SkillFileError` naming the field."""
    r = _Reader(path)
    fmt = r.get(d, "format", "")
    if fmt != FORMAT:
        raise r.fail("format", f"expected {FORMAT!r}, got {fmt!r} (not a reflexd skill file?)")
    ver = r.number(d, "version", "", integer=True)
    if ver > VERSION or ver < 1:
        raise r.fail("version", f"version {ver} is not supported (this reflexd reads 1..{VERSION})")
    ordinary = r.dmp(r.get(d, "ordinary", ""), "ordinary", 3)
    stiffness = r.dmp(r.get(d, "stiffness", ""), "stiffness", 1)
    re_ = r.get(d, "reactive", "")
    bd = r.get(re_, "basis", "reactive")
    try:
        groups_raw = r.get(bd, "groups", "reactive.basis")
        if not isinstance(groups_raw, list):
            raise r.fail("reactive.basis.groups", "expected a list")
        groups = []
        for j, g in enumerate(groups_raw):
            try:
                groups.append(EnhancementGroup.from_dict(g))
            except (ValueError, TypeError, KeyError) as e:
                raise r.fail(f"reactive.basis.groups[{j}]", str(e)) from None
        basis = ReactiveBasis(
            r.number(bd, "sigma_lo", "reactive.basis"), r.number(bd, "sigma_hi", "reactive.basis"),
            r.number(bd, "n_kernels", "reactive.basis", positive=True, integer=True),
            r.string(bd, "normalise", "reactive.basis"),
            r.number(bd, "gate_frac", "reactive.basis", positive=True),
            r.number(bd, "overlap", "reactive.basis", positive=True),
            r.number(bd, "node_scale", "reactive.basis", positive=True), groups)
    except SkillFileError:
        raise
    except ValueError as e:
        raise r.fail("reactive.basis", str(e)) from None
    for j, g in enumerate(basis.groups):
        if g.W.shape[0] != basis.n_kernels:
            raise r.fail(f"reactive.basis.groups[{j}]",
                         f"expects {g.W.shape[0]} inputs, the basis has {basis.n_kernels} kernels")
    classes = r.get(re_, "classes", "reactive")
    if not isinstance(classes, list) or not classes:
        raise r.fail("reactive.classes", "expected a non-empty list")
    names, weights, ratios = [], [], []
    for k, c in enumerate(classes):
        w = f"reactive.classes[{k}]"
        names.append(r.string(c, "name", w))
        weights.append(r.array(r.get(c, "weights", w), f"{w}.weights", (basis.n_columns, 4)))
        ratios.append(r.number(c, "duration_ratio", w, positive=True))
    ranks = r.get(re_, "ranks", "reactive")
    if not isinstance(ranks, list) or len(ranks) != 4 or not all(isinstance(x, int) for x in ranks):
        raise r.fail("reactive.ranks", "expected a list of 4 integers")
    sc_raw = r.get(re_, "style_coefficients", "reactive")
    if not isinstance(sc_raw, list) or len(sc_raw) != 4:
        raise r.fail("reactive.style_coefficients", "expected a list of 4 arrays")
    style = [r.array(v, f"reactive.style_coefficients[{a}]", (len(names), ranks[a]))
             for a, v in enumerate(sc_raw)]
    try:
        rules = RuleBase.from_dict(r.get(d, "rules", ""))
    except ValueError as e:
        raise r.fail("rules", str(e)) from None
    if rules.n_rules != len(names) or list(rules.rule_names) != names:
        raise r.fail("rules", f"expected one rule per class {names}, got {list(rules.rule_names)}")
    ranges_raw = r.get(d, "ranges", "")
    ranges = {}
    for name in rules.input_names:
        v = r.array(r.get(ranges_raw, name, "ranges"), f"ranges.{name}", (2,))
        ranges[name] = (float(v[0]), float(v[1]))
    board = r.array(r.get(d, "board_size_m", ""), "board_size_m", (2,))
    smap_raw = r.get(d, "strategy_map", "")
    if not isinstance(smap_raw, dict):
        raise r.fail("strategy_map", "expected an object")
    smap = {str(k): r.number(smap_raw, k, "strategy_map") for k in smap_raw}
    curve_raw = r.get(d, "learning_curve", "")
    if not isinstance(curve_raw, list):
        raise r.fail("learning_curve", "expected a list")
    curve = [LearningCurvePoint(r.number(p, "groups", f"learning_curve[{i}]", integer=True),
                                r.number(p, "columns", f"learning_curve[{i}]", integer=True),
                                r.number(p, "forcing_rel_rmse", f"learning_curve[{i}]"),
                                r.number(p, "path_rmse_m", f"learning_curve[{i}]"),
                                r.number(p, "update", f"learning_curve[{i}]", integer=True)
                                if isinstance(p, dict) and "update" in p else 0)
             for i, p in enumerate(curve_raw)]
    emg = r.get(d, "emg", "")
    prov = r.get(d, "provenance", "")
    if not isinstance(emg, dict):
        raise r.fail("emg", "expected an object")
    if not isinstance(prov, dict):
        raise r.fail("provenance", "expected an object")
    stats = None
    if "learning_statistics" in d:
        stats = r.statistics(d["learning_statistics"], names, basis)
    return Skill(ordinary, stiffness, basis, names, np.array(weights), np.array(ratios), rules,
                 ranges, (float(board[0]), float(board[1])), smap, curve, ranks, style,
                 r.number(d, "obstacle_size_m", "", positive=True), prov, emg, stats)


def _json_depth(text: str) -> int:
    """The deepest nesting of brackets outside strings (vectorised: a 16 MiB file in
    well under a second). Text that is not JSON may be over-counted; it fails to
    decode anyway."""
    bare = _JSON_STRING.sub("", text).encode("utf-8", "replace")
    if not bare:
        return 0
    steps = _OPEN[np.frombuffer(bare, dtype=np.uint8)]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def loads_skill(text: str | bytes, path: str | None = None) -> Skill:
    """A skill from the text of a skill file; ``path`` names it in errors.

    Raises:
        SkillFileError: not UTF-8, not JSON, nested deeper than
            :data:`MAX_JSON_DEPTH`, or not a valid skill (naming the field).
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as e:
            raise SkillFileError("<file>", f"not UTF-8 text (byte {e.start})", path) from None
    depth = _json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise SkillFileError("<file>", f"nested {depth} deep, more than the {MAX_JSON_DEPTH} levels "
                                       "a skill file may have", path)
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise SkillFileError("<file>", f"not valid JSON ({e.msg} at line {e.lineno})", path) from None
    except RecursionError:  # the depth check above should make this unreachable
        raise SkillFileError("<file>", f"nested more than {MAX_JSON_DEPTH} levels deep", path) from None
    return skill_from_dict(d, path)


def load_skill(path: str | Path) -> Skill:
    """Read a skill file; raises :class:`SkillFileError` naming the file and field
    (also for a file nested too deeply, :func:`loads_skill`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SkillFileError("<file>", "no such file", str(path)) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SkillFileError("<file>", f"cannot read: {e}", str(path)) from None
    return loads_skill(text, str(path))
