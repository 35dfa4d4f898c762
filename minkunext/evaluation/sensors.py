"""Recall between the runs of two sensors: the PointNetVLAD protocol with only the true
neighbours of (database run of one sensor, query run of another) kept, so a model is scored on
retrieving one sensor's submaps with another's."""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .recall import evaluate_descriptors

SensorPair = Tuple[str, str]  # (sensor of the database runs, sensor of the query runs)


def _check_sensors(sensors: Sequence[Optional[str]], runs: int) -> None:
    if len(sensors) != runs:
        raise ValueError(f"sensors: expected one sensor per test run ({runs}), got "
                         f"{len(sensors)}")


def sensor_pairs(sensors: Sequence[Optional[str]]) -> List[SensorPair]:
    """Every (database sensor, query sensor) with at least one pair of different runs of them;
    runs of an unknown sensor (None) take part in none."""
    known = [(i, s) for i, s in enumerate(sensors) if s is not None]
    return sorted({(a, b) for i, a in known for j, b in known if i != j})


def sensor_pair_queries(query_sets: Sequence[Dict[int, dict]], sensors: Sequence[Optional[str]],
                        database_sensor: str, query_sensor: str) -> List[Dict[int, dict]]:
    """A copy of ``query_sets`` keeping only the true neighbours that queries of a
    ``query_sensor`` run have in ``database_sensor`` runs (the rest emptied: the protocol
    skips a query without a true neighbour)."""
    _check_sensors(sensors, len(query_sets))
    out = []
    for j, qs in enumerate(query_sets):
        keep = sensors[j] == query_sensor
        out.append({k: {key: (v if not isinstance(key, int) or (
            keep and sensors[key] == database_sensor) else [])
            for key, v in entry.items()} for k, entry in qs.items()})
    return out


def _restrict(query_sets: Sequence[Dict[int, dict]], runs: Sequence[int]) -> List[Dict[int, dict]]:
    """The query sets of ``runs`` alone, their run keys renumbered to positions in ``runs``
    (keys of other runs dropped)."""
    pos = {r: n for n, r in enumerate(runs)}
    return [{k: {(pos[key] if isinstance(key, int) else key): v for key, v in entry.items()
                 if not isinstance(key, int) or key in pos}
             for k, entry in query_sets[r].items()} for r in runs]


def recall_by_sensor(database_sets: Sequence[Dict[int, dict]],
                     query_sets: Sequence[Dict[int, dict]],
                     database_descriptors: Sequence[np.ndarray],
                     query_descriptors: Sequence[np.ndarray],
                     sensors: Sequence[Optional[str]], **kwargs) -> Dict[SensorPair, dict]:
    """:func:`~minkunext.evaluation.recall.evaluate_descriptors` for every sensor pair of
    :func:`sensor_pairs` that has a query with a true neighbour; ``sensors``: one per test run
    (the order of the sets); ``kwargs`` go to ``evaluate_descriptors``. Each pair is evaluated
    on the runs of its sensors alone, numbered in their order, so a (sensor, same sensor) result
    is the protocol's on that sensor's runs, hit tables included (pairable with it)."""
    _check_sensors(sensors, len(database_sets))
    out = {}
    for db_sensor, q_sensor in sensor_pairs(sensors):
        kept = sensor_pair_queries(query_sets, sensors, db_sensor, q_sensor)
        if not any(isinstance(key, int) and v for qs in kept for e in qs.values()
                   for key, v in e.items()):
            continue  # these runs never pass the same places
        runs = [i for i, s in enumerate(sensors) if s in (db_sensor, q_sensor)]
        out[(db_sensor, q_sensor)] = evaluate_descriptors(
            [database_sets[i] for i in runs], _restrict(kept, runs),
            [database_descriptors[i] for i in runs], [query_descriptors[i] for i in runs],
            **kwargs)
    return out


def pair_name(area: str, pair: SensorPair) -> str:
    """The results key of one sensor pair of an area."""
    return f"{area}: database {pair[0]}, queries {pair[1]}"


__all__ = ["SensorPair", "pair_name", "recall_by_sensor", "sensor_pair_queries", "sensor_pairs"]
