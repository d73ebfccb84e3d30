"""The online EMG filter restarts after a gap in the stream (:class:`EmgInput`).

A gap is an arrival silence beyond the staleness limit, a batch reporting more
than ``max_bridged_samples`` lost samples, or a jump of more than that many
sample periods in the stamps. After one, the filter's outputs must be exactly
those of a freshly constructed filter fed the post-gap samples, and the tick
reports the restart as a warning event next to the supervisor's staleness ones.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reflexd.daemon.loop.tick import EMG_MAX_BRIDGED_SAMPLES, EmgInput, PassiveLaw, Tick
from reflexd.daemon.recording.record import PASSIVE_SUPERVISOR
from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import Check, EventKind, SupervisorConfig
from reflexd.drivers.replay import ArmTrack, EmgTrack, ReplayArm, ReplayEmg
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import EmgBatch
from reflexd.sim_backend.emg import SAMPLE_PERIOD_NS, SimEmg
from reflexd.sim_backend.emg_config import SimEmgConfig
from reflexd.skills.emg import EmgStiffnessFilter
from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap

MS = 1_000_000
CAL = EmgCalibration(rest=np.full(8, 2.0), mvc=np.full(8, 30.0))
SMAP = StiffnessMap()
STALE_NS = SupervisorConfig().emg_stale_ns


def fresh() -> EmgStiffnessFilter:
    return EmgStiffnessFilter(CAL, SMAP)


def noise(n: int, seed: int = 1, scale: float = 25.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(np.rint(scale * rng.standard_normal((n, 8))), -128, 127).astype(np.int8)


def track(batches: list[tuple[int, np.ndarray, np.ndarray, int]]) -> EmgTrack:
    """(due_ns, stamps, samples, lost) per batch -> an EmgTrack."""
    sizes = [len(b[1]) for b in batches]
    return EmgTrack(due_ns=np.array([b[0] for b in batches], dtype=np.int64),
                    bounds=np.concatenate(([0], np.cumsum(sizes))).astype(np.int64),
                    stamp_ns=np.concatenate([b[1] for b in batches]).astype(np.int64),
                    samples=np.concatenate([b[2] for b in batches]),
                    lost=np.array([b[3] for b in batches], dtype=np.int64))


def regular(samples: np.ndarray, first_k: int = 0, due0_ns: int = 10 * MS) -> list:
    """Notifications of 2 samples on the 200 Hz grid from sample ``first_k``, each due 1 ms
    after its second sample."""
    out = []
    for j in range(0, samples.shape[0], 2):
        k = first_k + j
        stamps = (k + np.arange(2)) * SAMPLE_PERIOD_NS
        out.append((due0_ns + int(stamps[-1]), stamps, samples[j:j + 2], 0))
    return out


def drive(emg_input: EmgInput, end_ns: int, step_ns: int = MS) -> list[tuple[EmgBatch, float]]:
    """Poll every ``step_ns`` up to ``end_ns``: the non-empty batches and the x after each."""
    out = []
    for now in range(0, end_ns + 1, step_ns):
        b = emg_input.poll(now)
        if len(b):
            out.append((EmgBatch(b.stamp_ns.copy(), b.samples.copy(), b.lost), emg_input.x))
    return out


def fresh_outputs(batches: list[EmgBatch], first_sample: int = 0) -> list[float]:
    """A freshly constructed filter fed the batches (the first from ``first_sample`` on)."""
    f = fresh()
    xs = [f.process(batches[0].samples[first_sample:])]
    xs += [f.process(b.samples) for b in batches[1:]]
    return xs


def opened(emg) -> EmgInput:
    emg.open()
    e = EmgInput(emg, fresh(), SMAP)
    e.start(0, STALE_NS)
    return e


# ------------------------------------------------------------------ the filter itself

def test_a_reset_filter_equals_a_fresh_one_exactly() -> None:
    before, after = noise(300, 1), noise(200, 2, scale=60.0)
    f = fresh()
    f.process(before)
    f.reset()
    g = fresh()
    for i in range(0, 200, 2):
        assert f.process(after[i:i + 2]) == g.process(after[i:i + 2])
        assert (f.envelope, f.activation, f.n_samples) == (g.envelope, g.activation, g.n_samples)


# ------------------------------------------------------------------ at the EmgInput

def test_after_a_link_outage_the_filter_restarts_as_a_fresh_one() -> None:
    # strong activation before and after a 600 ms outage: resuming the old state would
    # start from the pre-outage envelope instead of a fresh filter's
    cfg = SimEmgConfig(activation_level=0.8, disconnect_at_s=1.0, reconnect_at_s=1.6, seed=3)
    e = opened(SimEmg(cfg))
    got = drive(e, 2500 * MS)
    stamps = np.array([int(b.stamp_ns[0]) for b, _ in got])
    i = int(np.nonzero(np.diff(stamps) > 100 * MS)[0][0]) + 1  # the first batch after the outage
    assert e.restarts == 1
    assert [x for _, x in got[i:]] == fresh_outputs([b for b, _ in got[i:]])
    # re-filling from the zero state, the stiffness starts at the low end and rises
    assert got[i - 1][1] > 2.0 and got[i][1] == SMAP.x_min and got[i + 40][1] > 2.0
    # and the batches before the outage are what a fresh filter gives from the start
    assert [x for _, x in got[:i]] == fresh_outputs([b for b, _ in got[:i]])


def test_a_batch_reporting_lost_samples_beyond_the_limit_restarts_the_filter() -> None:
    n = EMG_MAX_BRIDGED_SAMPLES
    s = noise(400, 4)
    batches = regular(s[:200])
    # the driver reports the loss on a later batch, with the stamps already on the grid
    # (the MYO sample clock detects a loss a window late): only the count says so
    later = regular(s[200:], first_k=200)
    due, st, sm, _ = later[0]
    later[0] = (due, st, sm, n + 1)
    e = opened(ReplayEmg(track(batches + later)))
    got = drive(e, 2 * 10**9)
    assert e.restarts == 1
    assert [x for _, x in got[100:]] == fresh_outputs([b for b, _ in got[100:]])


def test_lost_samples_up_to_the_limit_are_bridged() -> None:
    n = EMG_MAX_BRIDGED_SAMPLES
    s = noise(400, 5)
    batches = regular(s[:200])
    later = regular(s[200:], first_k=200 + n)  # n samples missing from the grid, and counted
    due, st, sm, _ = later[0]
    later[0] = (due, st, sm, n)
    e = opened(ReplayEmg(track(batches + later)))
    got = drive(e, 2 * 10**9)
    assert e.restarts == 0
    assert [x for _, x in got] == fresh_outputs([b for b, _ in got])  # one continuous filter


def test_a_jump_in_the_stamps_inside_a_batch_restarts_before_the_post_gap_samples() -> None:
    n = EMG_MAX_BRIDGED_SAMPLES
    s = noise(206, 6)
    batches = regular(s[:200])
    # one burst of 6 samples: 3 on the grid, then a jump of n + 1 missing samples, lost not reported
    k = np.array([200, 201, 202, 204 + n, 205 + n, 206 + n])
    burst = (batches[-1][0] + 5 * MS, k * SAMPLE_PERIOD_NS, s[200:206], 0)
    e = opened(ReplayEmg(track(batches + [burst])))
    got = drive(e, 2 * 10**9)
    assert e.restarts == 1
    last_batch, x = got[-1]
    assert x == fresh_outputs([last_batch], first_sample=3)[0]
    assert e.filter.n_samples == 3


def test_a_silence_beyond_the_staleness_limit_restarts_the_filter() -> None:
    # no sample is missing, the backlog just arrives late (a BLE stall): the filter has
    # not been fed while the tick used the safe stiffness, so it starts again too
    s = noise(400, 7)
    batches = regular(s)
    stall = 100
    late = [(due + STALE_NS + 20 * MS if j >= stall else due, st, sm, lost)
            for j, (due, st, sm, lost) in enumerate(batches)]
    late = [(max(b[0] for b in late[:j + 1]), *late[j][1:]) for j in range(len(late))]
    e = opened(ReplayEmg(track(late)))
    got = drive(e, 4 * 10**9)
    assert e.restarts == 1
    i = next(j for j, (b, _) in enumerate(got) if int(b.stamp_ns[0]) >= 2 * stall * SAMPLE_PERIOD_NS)
    assert [x for _, x in got[i:]] == fresh_outputs([b for b, _ in got[i:]])


def test_a_gap_before_any_sample_is_no_restart() -> None:
    s = noise(40, 8)
    e = opened(ReplayEmg(track(regular(s, due0_ns=500 * MS))))  # the first batch after 500 ms
    drive(e, 10**9)
    assert e.restarts == 0 and not e.has_event


# ------------------------------------------------------------------ at the tick

def static_arm(n: int) -> ReplayArm:
    model = TouchModel()
    q = np.repeat(np.array([[0.0, 0.3, -0.3]]), n, axis=0)
    t = ArmTrack(stamp_ns=np.arange(n) * MS, q_rad=q, qd_rad_s=np.zeros((n, 3)),
                 gimbal_rad=np.zeros((n, 3)), buttons=np.zeros(n, dtype=np.int64),
                 p_board_tool_m=np.array([model.fk(qi) for qi in q]))
    return ReplayArm(t, model=model, limits=model.limits, period_s=0.001)


@pytest.mark.parametrize("stale_ms", [100.0, 40.0])
def test_the_tick_logs_the_restart_as_a_warning_event_with_the_staleness_limit(stale_ms: float) -> None:
    s = noise(200, 9)
    gap_ms = 70  # stale for the 40 ms limit only
    batches = regular(s[:100]) + regular(s[100:], first_k=100, due0_ns=10 * MS + gap_ms * MS)
    emg = ReplayEmg(track(batches))
    arm = static_arm(1400)
    sup = Supervisor(dataclasses.replace(PASSIVE_SUPERVISOR, emg_stale_ms=stale_ms), arm.limits)
    e = EmgInput(emg, fresh(), SMAP)
    tick = Tick(arm, PassiveLaw(arm.model, arm.limits.tau_max_nm), sup, emg=e)
    events = []
    with arm, emg:
        tick.start(0)
        for k in range(1300):
            rec = tick.step(k * MS, k)
            events += [ev for ev in rec.events if ev.detail["check"] == Check.EMG_RESTART.value]
    if stale_ms == 100.0:
        assert events == [] and e.restarts == 0
        return
    assert e.restarts == 1 and len(events) == 1
    ev = events[0]
    assert ev.kind is EventKind.WARNING and ev.from_state is ev.to_state
    assert "EMG filter restarted" in ev.reason and "stale" in ev.reason
    assert ev.detail["stale_ns"] > 40 * MS and ev.detail["lost"] == 0
    assert ev.to_dict()["detail"]["check"] == "emg_restart"
