"""Recall between sensors: only (database run of one sensor, query run of another) pairs count."""
import numpy as np
import pytest

from minkunext.evaluation.recall import evaluate_descriptors
from minkunext.evaluation.sensors import (pair_name, recall_by_sensor, sensor_pair_queries,
                                          sensor_pairs)

PLACES = 5


def _sets(runs: int):
    """``runs`` runs passing the same PLACES places; every submap a query, true neighbours the
    same place in every other run."""
    db, q = [], []
    for r in range(runs):
        entries = {i: {"query": f"run_{r}/{i}.bin", "northing": 10.0 * i, "easting": 0.0}
                   for i in range(PLACES)}
        db.append(entries)
        q.append({i: {**e, **{o: [i] for o in range(runs) if o != r}}
                  for i, e in entries.items()})
    return db, q


def _descriptors(shift: int) -> np.ndarray:
    return np.eye(PLACES, dtype=np.float32)[(np.arange(PLACES) + shift) % PLACES]


def test_only_the_pairs_of_the_two_sensors_count():
    sensors = ["a", "b", "a"]  # run 1's descriptors name the next place: never right vs a
    db, q = _sets(3)
    desc = [_descriptors(0), _descriptors(1), _descriptors(0)]
    assert sensor_pairs(sensors) == [("a", "a"), ("a", "b"), ("b", "a")]  # one b run: no (b, b)
    got = recall_by_sensor(db, q, desc, desc, sensors)
    assert sorted(got) == [("a", "a"), ("a", "b"), ("b", "a")]
    assert got[("a", "a")]["ar@1"] == pytest.approx(100.0)
    assert got[("a", "b")]["ar@1"] == pytest.approx(0.0)
    assert got[("b", "a")]["ar@1"] == pytest.approx(0.0)
    # (a, a) is the protocol on the a runs alone: 2 (database, query) pairs of 5 queries
    alone = evaluate_descriptors([db[0], db[2]], [{k: {**{x: y for x, y in e.items()
                                                           if not isinstance(x, int)}, 1 - j: [k]}
                                                   for k, e in q[r].items()}
                                                  for j, r in enumerate((0, 2))],
                                 [desc[0], desc[2]], [desc[0], desc[2]])
    assert got[("a", "a")]["recall_at_n"] == alone["recall_at_n"]
    assert got[("a", "a")]["hits"] == alone["hits"]  # runs numbered as alone: pairable
    assert len(got[("a", "a")]["hits"]["rank"]) == 2 * PLACES
    assert len(got[("a", "b")]["hits"]["rank"]) == 2 * PLACES  # run 1's queries vs runs 0, 2
    # all runs together mix the two: neither 0 nor 100
    mixed = evaluate_descriptors(db, q, desc, desc)["ar@1"]
    assert 0.0 < mixed < 100.0


def test_kept_neighbours_and_refusals():
    db, q = _sets(3)
    kept = sensor_pair_queries(q, ["a", "b", None], "a", "b")
    assert kept[1][2] == {"query": "run_1/2.bin", "northing": 20.0, "easting": 0.0, 0: [2],
                          2: []}  # the run of unknown sensor drops out
    assert all(v == [] for qs in (kept[0], kept[2]) for e in qs.values()
               for k, v in e.items() if isinstance(k, int))
    assert q[1][2][2] == [2]  # the input is not changed
    assert sensor_pairs(["a", None, None]) == []
    with pytest.raises(ValueError, match=r"one sensor per test run \(3\), got 2"):
        sensor_pair_queries(q, ["a", "b"], "a", "b")
    assert pair_name("synth", ("pushbroom", "spinning")) == \
        "synth: database pushbroom, queries spinning"


def test_runs_that_never_meet_give_no_pair():
    db, q = _sets(2)
    for qs in q:  # the two runs pass different places
        for e in qs.values():
            for k in [k for k in e if isinstance(k, int)]:
                e[k] = []
    q[0][0][1] = [0]  # except one query of run 0 (a) in run 1 (b)
    desc = [_descriptors(0), _descriptors(0)]
    assert sorted(recall_by_sensor(db, q, desc, desc, ["a", "b"])) == [("b", "a")]
