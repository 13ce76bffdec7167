"""The arm's world beside its fusion (analysis.chain_pipeline): the forked world's pieces are
simulate's run to the bit, their completeness stamps hold, and the feed hands the readings on
in run_estimator's order."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from analysis import chain_eval
from analysis.chain_pipeline import (
    StampOrderedFeed,
    WorldPiece,
    _pack,
    _unpack,
    world_pieces,
)
from conftest import assert_same_readings
from sim.chain_scenario import OpenLoopRun, chain_scenario_named, join_runs, simulate
from sim.chain_sensors import ChainWireReading


@pytest.fixture(scope="module")
def scenario():
    """arm3_open cut to 5 s, with 10 % drops and 3 ms of jitter: stamps out of true-time
    order across the pieces' boundaries."""
    base = chain_scenario_named("arm3_open")
    timing = msgspec.structs.replace(base.timing, jitter_s=0.003, drop_probability=0.1)
    return msgspec.structs.replace(base, duration_s=5.0, timing=timing)


def test_the_forked_world_is_simulate_to_the_bit(scenario):
    pieces = list(world_pieces(scenario, chunk_s=0.4, pipeline=True))
    assert len(pieces) == math.ceil(5.0 / 0.4)
    whole = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    joined = join_runs([p.run for p in pieces])
    for name in ("t_s", "q_rad", "qd_rad_per_s", "pressure_pa"):
        np.testing.assert_array_equal(getattr(joined, name), getattr(whole, name))
    for kind in ("imu", "wire", "mocap"):
        assert_same_readings(getattr(joined, kind), getattr(whole, kind))
    # every fused reading of a later piece is stamped at or after an earlier one's promise
    for i, piece in enumerate(pieces[:-1]):
        later = [r.t_stamp_s for p in pieces[i + 1:] for kind in ("imu", "wire")
                 for r in getattr(p.run, kind) if r is not None]
        assert min(later) >= piece.complete_until_s
        assert piece.complete_until_s > piece.run.t_s[0]   # and it promises something
    assert pieces[-1].complete_until_s == math.inf
    alone = list(world_pieces(scenario, pipeline=False))
    assert len(alone) == 1 and alone[0].complete_until_s == math.inf


def _after(run):
    """A result of the whole run that the world process computes: its readings' stamps and
    the last state (the pipe must bring back what the run gave there)."""
    return {"stamps": np.array([r.t_stamp_s for r in run.imu if r is not None]),
            "q_end": run.q_rad[-1].copy(), "samples": int(run.t_s.size)}


@pytest.mark.parametrize("pipeline", [True, False])
def test_the_world_process_works_on_the_whole_run_after_its_pieces(scenario, pipeline):
    """``after`` of the whole run comes back once the pieces are all taken (not before),
    equal to after(simulate(...)) in this process, forked or not."""
    pieces = world_pieces(scenario, chunk_s=0.4, pipeline=pipeline, after=_after)
    assert pieces.after_result is None
    taken = list(pieces)
    assert taken[-1].complete_until_s == math.inf
    whole = _after(simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True))
    got = pieces.after_result
    assert got["samples"] == whole["samples"] == sum(p.run.t_s.size for p in taken)
    np.testing.assert_array_equal(got["stamps"], whole["stamps"])
    np.testing.assert_array_equal(got["q_end"], whole["q_end"])
    assert world_pieces(scenario, pipeline=pipeline).after_result is None


def test_the_feed_hands_on_readings_in_run_estimators_order(scenario):
    """Tick by tick, the feed over the forked pieces against chain_eval._readings' sorted
    events taken while their stamp is at or before the tick: the same readings, in the same
    order, and every tick reached."""
    run = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    events = chain_eval._readings(run)
    ticks = chain_eval._ticks(scenario)
    expected, i = [], 0
    for t in ticks:
        batch = []
        while i < len(events) and events[i][0] <= t:
            batch.append((events[i][2], events[i][3]))
            i += 1
        expected.append(batch)
    feed, got, k = StampOrderedFeed(), [], 0
    for piece in world_pieces(scenario, chunk_s=0.3, pipeline=True):
        feed.add(piece)
        while k < ticks.size and feed.ready(ticks[k]):
            got.append(feed.take(ticks[k]))
            k += 1
    assert k == ticks.size
    assert [len(b) for b in got] == [len(b) for b in expected]
    for batch_got, batch_expected in zip(got, expected, strict=True):
        assert [kind for kind, _ in batch_got] == [kind for kind, _ in batch_expected]
        for (_, a), (_, b) in zip(batch_got, batch_expected, strict=True):
            assert a.t_stamp_s == b.t_stamp_s
            for name in a.__slots__:
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_feed_is_not_ready_past_what_it_was_promised():
    feed = StampOrderedFeed()
    assert not feed.ready(0.0)
    reading = ChainWireReading(0.2, np.zeros((1, 3)))
    run = OpenLoopRun(t_s=np.zeros(0), q_rad=np.zeros((0, 2)), qd_rad_per_s=np.zeros((0, 2)),
                      pressure_pa=np.zeros((0, 1, 3)), imu=[], wire=[None, reading])
    feed.add(WorldPiece(run, 0.25))
    assert feed.ready(0.24) and not feed.ready(0.25)
    assert feed.take(0.1) == []
    assert feed.take(0.2) == [("wire", reading)]


def test_a_piece_whose_samples_were_all_dropped_crosses_the_pipe():
    assert _unpack(_pack([None, None], "wire"), "wire") == [None, None]
    assert _pack(None, "imu") is None and _unpack(None, "imu") is None
