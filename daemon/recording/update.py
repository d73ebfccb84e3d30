"""Recorded trials added to a learned skill: ``reflexd learn --update``.

New reactive classes and new demonstrations of known classes are added to a
skill learned earlier, without refitting what was learned
(:func:`reflexd.skills.skill.update_skill`): the result equals a batch
:func:`reflexd.daemon.recording.learn.learn_from_trials` on all the trials
with the skill's EMG calibration and its first learn's configuration.

* **EMG.** The new trials' stiffness profiles use the calibration and the
  stiffness map stored in the skill (``skill.emg``), exactly as a batch learn
  given that calibration. A ``calibration`` given here replaces the stored one
  for these trials and is stored in the result, so later updates use it too.
  The map cannot be replaced: the stiffness DMP and every learned stiffness
  reaction are on the stored map's scale, so a different map is refused.
* **Provenance.** Each update appends an entry to the result's
  ``provenance["updates"]``: the recordings, the trials, the classes added and
  extended, the enhancement groups before and after, whether the calibration
  was the stored one, and the time (UTC, ISO 8601).
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence

from reflexd.daemon.recording.learn import trial_to_demo
from reflexd.drivers.types import EMG_RATE_HZ, Trial
from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap
from reflexd.skills.skill import Skill, update_skill

__all__ = ["update_from_trials"]


def update_from_trials(skill: Skill, trials: Sequence[Trial], *,
                       calibration: EmgCalibration | None = None,
                       smap: StiffnessMap | None = None,
                       sources: Sequence[str] = ()) -> Skill:
    """``skill`` with the reactive ``trials`` added (module docstring); ``skill``
    itself is not changed.

    Args:
        skill: a skill learned by :func:`learn_from_trials` (it must carry
            learning statistics and its EMG calibration and map).
        trials: reactive trials, at least one.
        calibration: replaces the stored calibration for these trials and
            onward; None uses the stored one.
        smap: the stiffness map the caller expects; None, or equal to the
            stored one.
        sources: the recordings the trials came from (provenance).

    Raises:
        ValueError: no trials; an ordinary trial; a skill without learning
            statistics or without (or with a malformed) EMG calibration and
            map; a map or EMG rate other than the stored ones; a reaction that
            would change the learned window (all naming what to do).
    """
    if skill.learning is None:
        raise ValueError("the skill has no learning statistics (it was written by an earlier "
                         "reflexd): an update needs them; relearn in batch (reflexd learn with all "
                         "the recordings, without --update)")
    if not trials:
        raise ValueError("nothing to update: no trials given")
    ordinary = [t.trial_id for t in trials if t.obstacle is None]
    if ordinary:
        raise ValueError(
            f"ordinary trials cannot be added by an update ({', '.join(ordinary)}): they define "
            "the ordinary and stiffness DMPs every reaction is measured from, so every learned "
            "reaction would change; relearn in batch with all the recordings")
    stored_cal, stored_map = _stored_emg(skill)
    if smap is not None and smap != stored_map:
        raise ValueError(f"the stiffness map {smap.to_dict()} is not the skill's "
                         f"{stored_map.to_dict()}: the stiffness DMP and the learned stiffness "
                         "reactions are on the skill's map's scale; relearn in batch to change it")
    cal = calibration if calibration is not None else stored_cal
    demos = [trial_to_demo(t, cal, stored_map, skill.strategy_map) for t in trials]
    record = {
        "recordings": list(sources),
        "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "calibration": "stored" if calibration is None else "given",
        "synthetic": all(t.synthetic for t in trials),
    }
    out = update_skill(skill, demos, record=record)
    if calibration is not None:
        out.emg = dict(out.emg) | {"calibration": calibration.to_dict()}
    if isinstance(out.provenance.get("labels"), list):
        out.provenance["labels"] = sorted(set(out.provenance["labels"])
                                          | {t.label.key for t in trials})
    return out


def _stored_emg(skill: Skill) -> tuple[EmgCalibration, StiffnessMap]:
    """The calibration and map in ``skill.emg``; ValueError naming what is wrong."""
    emg = skill.emg
    missing = [k for k in ("calibration", "map", "fs_hz") if k not in emg]
    if missing:
        raise ValueError(f"the skill's emg section lacks {', '.join(missing)}: an update computes "
                         "the new trials' stiffness with the skill's EMG calibration and map; "
                         "relearn in batch")
    if emg["fs_hz"] != EMG_RATE_HZ:
        raise ValueError(f"the skill's EMG was learned at emg.fs_hz = {emg['fs_hz']!r}, this reflexd "
                         f"records at {EMG_RATE_HZ} Hz; relearn in batch")
    try:
        return EmgCalibration.from_dict(emg["calibration"]), StiffnessMap.from_dict(emg["map"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"the skill's emg section is malformed ({e}); relearn in batch") from None
