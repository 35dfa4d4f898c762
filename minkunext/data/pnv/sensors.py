"""Which sensor recorded each run of an area (``Area.extra['sensor/<run>']``, written by the
synthetic town), run selection by sensor, and the named same-/cross-sensor protocols: training
runs of one sensor, test runs of another, in one area, evaluated by the same code."""
from __future__ import annotations

from dataclasses import replace
from typing import Dict, List, Optional, Sequence, Tuple, Union

from .areas import Area, get_area

PREFIX = "sensor/"
# the kinds of LiDAR a run can be recorded with (the synthetic town has one of each)
SENSOR_KINDS: Tuple[str, ...] = ("spinning", "pushbroom")

# name -> (sensor of the training runs, None: every run; sensor of the test runs)
SENSOR_PROTOCOLS: Dict[str, Tuple[Optional[str], str]] = {
    "same-sensor": ("spinning", "spinning"),
    "same-sensor-pushbroom": ("pushbroom", "pushbroom"),
    "cross-sensor": ("pushbroom", "spinning"),  # the paper's baseline: Oxford's push-broom -> Velodyne
    "cross-sensor-reverse": ("spinning", "pushbroom"),
    "two-sensor": (None, "spinning"),  # trained on both sensors' runs (cross-sensor positives)
}


def run_sensors(area: Union[str, Area]) -> Dict[str, str]:
    """{run: sensor} as the area records it (empty when it records none)."""
    area = get_area(area)
    return {k[len(PREFIX):]: v for k, v in area.extra.items() if k.startswith(PREFIX)}


def require_sensors(area: Union[str, Area]) -> Dict[str, str]:
    """:func:`run_sensors` of an area, refused by name where it records none."""
    area = get_area(area)
    known = run_sensors(area)
    if not known:
        raise ValueError(f"area {area.name!r} records no sensor per run (no '{PREFIX}<run>' "
                         "entries in its area.json): nothing to evaluate by sensor")
    return known


def select_runs(area: Union[str, Area], runs: Sequence[str], sensor: Optional[str]) -> List[str]:
    """The runs of ``runs`` recorded by ``sensor`` (None: all of them); refuses a sensor the area
    has no runs of, naming the area and the sensors it has."""
    if sensor is None:
        return list(runs)
    area = get_area(area)
    known = run_sensors(area)
    if not known:
        raise ValueError(f"sensor: area {area.name!r} records no sensor per run (no "
                         f"'{PREFIX}<run>' entries in its area.json), so {sensor!r} cannot be "
                         "selected")
    picked = [r for r in runs if known.get(r) == sensor]
    if not picked:
        have = sorted(set(known.values()))
        raise ValueError(f"sensor: area {area.name!r} has no runs of sensor {sensor!r} "
                         f"(its runs are of {have})")
    return picked


def sensor_area(area: Union[str, Area], sensor: str, runs: Optional[Sequence[str]] = None) -> Area:
    """The area restricted to the test runs of ``sensor`` (named ``<area>-<sensor>``): its
    evaluation sets hold only those runs. ``runs``: the run folders present (default: the ones
    the area records)."""
    area = get_area(area)
    pool = list(runs) if runs is not None else (list(area.test_runs) if area.test_runs else
                                                sorted(run_sensors(area)))
    return replace(area, name=f"{area.name}-{sensor}",
                   test_runs=tuple(select_runs(area, pool, sensor)))


def protocol_sensors(protocol: str) -> Tuple[Optional[str], str]:
    """(training sensor, None for every run; test sensor) of a named sensor protocol."""
    if protocol not in SENSOR_PROTOCOLS:
        raise ValueError(f"protocol: unknown {protocol!r}, expected one of "
                         f"{sorted(SENSOR_PROTOCOLS)}")
    return SENSOR_PROTOCOLS[protocol]


__all__ = ["SENSOR_KINDS", "SENSOR_PROTOCOLS", "require_sensors", "run_sensors", "select_runs", "sensor_area",
           "protocol_sensors"]
