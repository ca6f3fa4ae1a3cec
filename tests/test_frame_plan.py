"""Frames drawn ahead (cosim.network.frame_plan, docs/model.md section 3.9) change costs only.

FramePlan.finish against a brute-force sum of each frame's own bits and against
FrameService.finish_frame of a fresh service (random starts and needs, runs ending before
the need is met, unplanned starts, decoding errors); the planned frames against the union
of the runs asked for; and the lean open-loop path with and without plans: the same
per-packet delays, departures, drops and round outcomes.
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim import scenario
from cosim.engine import lean, sources
from cosim.engine.loop import Loop
from cosim.network.frame_plan import FramePlan
from cosim.network.service import BIT_TOL, FrameService
from cosim.spec import loop_spec


def _service(error_prob: float = 0.2) -> FrameService:
    return FrameService(5.0, 200, error_prob, fading="rayleigh", fading_seed=11, error_seed=12)


def _truth(svc: FrameService, k_start: int, need: float) -> tuple[int, float]:
    """First k with sum of bits(k_start..k) >= need - BIT_TOL, by a plain running sum."""
    bits = svc.bits(k_start, k_start + 4096)
    total = 0.0
    for i, b in enumerate(bits.tolist()):
        total += b
        if total >= need - BIT_TOL:
            return k_start + i, max(total - need, 0.0)
    raise AssertionError("need not met within 4096 frames")


def _union(starts: np.ndarray, ends: np.ndarray) -> set[int]:
    return {k for s, e in zip(starts.tolist(), ends.tolist(), strict=True) for k in range(s, e)}


def _runs(rng: np.random.Generator, n: int, k0: int) -> tuple[np.ndarray, np.ndarray]:
    starts = k0 + np.cumsum(rng.integers(0, 12, n))
    return starts, starts + rng.integers(1, 7, n)


def test_planned_frames_are_the_union_of_the_runs() -> None:
    svc, rng = _service(), np.random.default_rng(1)
    plan = FramePlan(svc, 0)
    starts, ends = _runs(rng, 300, 50)
    rng.shuffle(order := np.arange(starts.size))  # runs in any order
    plan.draw(starts[order], ends[order], 0)
    union = sorted(_union(starts, ends))
    assert plan._fa.tolist() == union
    bits = np.array([svc.bits(k, k + 1)[0] for k in union])
    assert np.allclose(plan._ca, np.cumsum(bits), rtol=0, atol=1e-9)
    # each frame's run ends where the next frame is not its successor
    fa, ea = plan._fa, plan._ea
    for p in range(fa.size):
        e = int(ea[p])
        assert fa[p:e].tolist() == list(range(int(fa[p]), int(fa[p]) + e - p))
        assert e == fa.size or fa[e] > fa[e - 1] + 1


@pytest.mark.parametrize("error_prob", [1e-3, 0.2, 0.6])
def test_finish_matches_the_frames_own_search(error_prob: float) -> None:
    svc, ref = _service(error_prob), _service(error_prob)
    rng = np.random.default_rng(2)
    plan = FramePlan(svc, 0)
    starts, ends = _runs(rng, 400, 10)
    plan.draw(starts, ends, 0)
    ks = np.sort(rng.integers(0, int(ends[-1]) + 20, 600))  # planned and unplanned starts
    ks[::3] = starts[rng.integers(0, starts.size, ks[::3].size)]  # many run starts
    ks.sort()
    ran_out = 0
    for k in ks.tolist():
        need = float(rng.choice([1.0, 200.0, 1000.0, 3000.0]) * rng.uniform(0.5, 1.5))
        p = int(np.searchsorted(plan._fa, k))
        if p < plan._fa.size and plan._fa[p] == k:
            run_bits = plan._ca[int(plan._ea[p]) - 1] - (plan._ca[p - 1] if p else 0.0)
            ran_out += run_bits < need
        kf, left = plan.finish(k, need)
        kr, lr = ref.finish_frame(k, need)
        kt, lt = _truth(ref, k, need)
        assert kf == kr == kt
        assert left == pytest.approx(lr, abs=1e-6) and left == pytest.approx(lt, abs=1e-6)
        assert left >= 0.0
    assert ran_out > 20 and 100 < plan.misses < ks.size - 100


def test_kept_runs_and_idle_hints() -> None:
    svc, ref = _service(), _service()
    rng = np.random.default_rng(3)
    plan = FramePlan(svc, 0)
    starts, ends = _runs(rng, 100, 0)
    plan.draw(starts, ends, 0)
    k_mid = int(starts[60])
    new_s, new_e = _runs(rng, 100, int(ends[-1]) + 5)
    plan.draw(new_s, new_e, k_mid)  # the runs ending after frame k_mid stay planned
    old = sorted(_union(starts, ends))
    kept = set()  # maximal runs of consecutive frames of the first plan, ending after k_mid
    for i, k in enumerate(old):
        if i + 1 == len(old) or old[i + 1] > k + 1:
            j = i
            while j > 0 and old[j - 1] == old[j] - 1:
                j -= 1
            if k + 1 > k_mid:
                kept.update(old[j:i + 1])
    assert set(plan._fa.tolist()) == kept | _union(new_s, new_e)
    misses, ks = plan.misses, starts[60:].tolist() + new_s.tolist()
    for k in ks:
        assert plan.finish(k, 300.0) == pytest.approx(ref.finish_frame(k, 300.0))
    assert plan.misses - misses < len(ks) / 2
    hint = plan.idle_finish(new_s, 800.0)
    for k, h in zip(new_s.tolist(), hint.tolist(), strict=True):
        p = int(np.searchsorted(plan._fa, k))
        run_end = int(plan._fa[int(plan._ea[p]) - 1])  # the last frame of k's run
        kt = _truth(ref, k, 800.0)[0]
        assert h == (kt if kt <= run_end else -1)
    assert (hint >= 0).sum() > 50


def _figures(overrides: list[str], plans: bool,
             monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, np.ndarray], Loop]:
    monkeypatch.setattr(lean, "PLAN_MIN_GAP", 0.0 if plans else float("inf"))
    monkeypatch.setattr(sources, "BATCH", 256)  # many batches (the same gaps: see sources)
    loop = Loop(loop_spec(scenario.load("scenarios/paper-table1.toml", overrides)))
    r = loop.run()
    rd = r.rounds
    out = {"j": rd.j, "cycle_time": rd.cycle_time, "lost": rd.lost, "any_drop": rd.any_drop,
           "t_applied": rd.t_applied,
           "counts": np.array([[c.arrived, c.delivered, c.dropped, c.queued]
                               for c in r.counts.values()])}
    for k in r.delays:
        out["delay_" + k] = r.delays[k]
        out["depart_" + k] = r.departures[k]
    return out, loop


SHORT = ['run.mode="open-loop"', "sensing.ks=1", 'sensing.arrivals="poisson"',
         "network.uplink.bandwidth=1.5e6", "network.downlink.bandwidth=1.5e6"]
CASES = {
    "light": ["run.duration=20", "sensing.period=0.02", "plant.dt=0.02"],
    "period-4ms-deadline": ["run.duration=8", "sensing.period=0.004", "plant.dt=0.004",
                            "network.uplink.deadline=0.0004", "network.uplink.decoding_error=0.1"],
    "heavier-both-deadlines": ["run.duration=2", "sensing.period=0.0004", "plant.dt=0.0004",
                               "network.uplink.deadline=0.002", "network.downlink.deadline=0.0005",
                               "network.downlink.snr=3"],
    "uplink-drops-all": ["run.duration=8", "sensing.period=0.004", "plant.dt=0.004",
                         "network.uplink.deadline=1e-6"],
    "slow-downlink": ["run.duration=8", "sensing.period=0.01", "plant.dt=0.01",
                      "network.downlink.bandwidth=0.4e6", "network.uplink.snr=5"],
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_lean_results_do_not_depend_on_plans(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    sets = SHORT + CASES[case]
    (a, on), (b, off) = _figures(sets, True, monkeypatch), _figures(sets, False, monkeypatch)
    lp = on._lean
    assert lp.on_batch is not None and off._lean.on_batch is None
    up, dn = lp._up_plan, lp._dn_plan
    assert up.misses < a["j"].size / 2 and dn.misses < a["j"].size / 2
    # runs left behind are dropped: a plan holds about one batch's runs
    assert up._fa.size <= 2 * 256 * lp._w_u and dn._fa.size <= 2 * 256 * lp._w_d
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k
    assert a["j"].size > 300
    if "deadline" in case or "drops" in case:
        assert a["any_drop"].any()
