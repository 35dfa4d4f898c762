"""Declarative definitions of the benchmark's areas: folders, CSVs, runs, test rectangles and
distance thresholds, and their JSON files. A synthetic town or a user's recordings plug in as one
more ``Area``."""
from __future__ import annotations

import json
import math
import numbers
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Dict, Optional, Tuple, Union
from ...files import require_file

# The run layout of the benchmark (Oxford's names), also of every area this package writes:
# a run's submaps and location CSV, for testing and for training.
SUBMAP_DIR, LOCATIONS_CSV = "pointcloud_20m", "pointcloud_locations_20m.csv"
TRAIN_SUBMAP_DIR = "pointcloud_20m_10overlap"
TRAIN_LOCATIONS_CSV = "pointcloud_locations_20m_10overlap.csv"

OXFORD_TEST_RUNS = (
    "2014-11-14-16-34-33", "2014-11-18-13-20-12", "2014-12-02-15-30-08", "2014-12-09-13-21-02",
    "2014-12-10-18-10-50", "2014-12-12-10-45-15", "2014-12-16-09-14-09", "2014-12-16-18-44-24",
    "2015-02-03-08-45-10", "2015-02-10-11-58-05", "2015-02-13-09-16-26", "2015-02-17-14-42-12",
    "2015-03-10-14-18-10", "2015-03-17-11-08-44", "2015-05-19-14-06-38", "2015-06-09-15-06-29",
    "2015-08-12-15-04-18", "2015-08-13-16-02-58", "2015-08-14-14-54-57", "2015-08-28-09-50-22",
    "2015-10-30-13-52-14", "2015-11-12-11-22-05", "2015-11-13-10-28-08",
)


@dataclass(frozen=True)
class Area:
    """One area of a place-recognition benchmark laid out like PointNetVLAD's."""

    name: str
    folder: str  # relative to the benchmark root
    test_runs: Optional[Tuple[str, ...]]  # by name; None = every run folder (sorted)
    test_dir: str
    test_csv: str
    train_dir: Optional[str] = None
    train_csv: Optional[str] = None
    test_centres: Tuple[Tuple[float, float], ...] = ()  # (northing, easting)
    test_half_size: float = 150.0  # |dn| < h and |de| < h (strict)
    all_queries: bool = False  # every submap of a test run is a query (Business)
    eval_radius: float = 25.0  # true neighbours: distance <= this
    positive_radius: float = 10.0
    non_negative_radius: float = 50.0
    drop_last_train_run: bool = False  # the released Oxford generator skips the last run
    points_per_submap: int = 4096
    database_margin: Optional[float] = None  # database: submaps within this of a test rectangle
    extra: Dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Distances finite and > 0, test centres finite, the submap size a positive integer."""
        for name in ("test_half_size", "eval_radius", "positive_radius", "non_negative_radius",
                     "database_margin"):
            v = getattr(self, name)
            if name == "database_margin" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"{name}: expected a finite number of metres > 0, got {v!r}")
        for c in self.test_centres:
            if len(c) != 2 or not all(isinstance(v, numbers.Real) and math.isfinite(v) for v in c):
                raise ValueError(f"test_centres: expected finite (northing, easting), got {c!r}")
        n = self.points_per_submap
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
            raise ValueError(f"points_per_submap: expected an integer >= 1, got {n!r}")


def _inhouse(name: str, centres) -> Area:
    return Area(name=name, folder="inhouse_datasets",
                test_runs=tuple(f"{name}_run{i}" for i in range(1, 6)),
                test_dir="pointcloud_25m_25", test_csv="pointcloud_centroids_25.csv",
                train_dir=None if name == "business" else "pointcloud_25m_10",
                train_csv=None if name == "business" else "pointcloud_centroids_10.csv",
                test_centres=tuple(centres), all_queries=name == "business",
                positive_radius=12.5)


AREAS: Dict[str, Area] = {
    "oxford": Area(
        name="oxford", folder="oxford", test_runs=OXFORD_TEST_RUNS, test_dir=SUBMAP_DIR,
        test_csv=LOCATIONS_CSV, train_dir=TRAIN_SUBMAP_DIR, train_csv=TRAIN_LOCATIONS_CSV,
        test_centres=((5735712.768124, 620084.402381), (5735611.299219, 620540.270327),
                      (5735237.358209, 620543.094379), (5734749.303802, 619932.693364)),
        drop_last_train_run=True),
    "university": _inhouse("university", ((363621.292362, 142864.19756),
                                          (364788.795462, 143125.746609),
                                          (363597.507711, 144011.414174))),
    "residential": _inhouse("residential", ((360895.486453, 144999.915143),
                                            (362357.024536, 144894.825301),
                                            (361368.907155, 145209.663042))),
    "business": _inhouse("business", ()),
}


def get_area(area) -> Area:
    """An Area by name, by the path of its JSON definition, or the Area itself."""
    if isinstance(area, Area):
        return area
    if isinstance(area, (str, os.PathLike)) and str(area).endswith(".json"):
        return load_area(area)
    if area not in AREAS:
        raise ValueError(f"area: unknown {area!r}, expected one of {sorted(AREAS)}, an area.json "
                         "or an Area")
    return AREAS[area]


def area_to_json(area: Area) -> bytes:
    """An Area as JSON (the ``area.json`` written next to a generated town)."""
    return json.dumps(asdict(area), indent=1).encode()


def load_area(path: Union[str, os.PathLike]) -> Area:
    """An Area from its JSON file; unknown or missing fields are refused naming the file."""
    path = require_file(path, "area file")
    try:
        d = json.loads(path.read_text())
        if not isinstance(d, dict):
            raise ValueError(f"expected a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - {f.name for f in fields(Area)})
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}")
        d["test_runs"] = tuple(d["test_runs"]) if d.get("test_runs") else None
        d["test_centres"] = tuple(tuple(float(v) for v in c) for c in d.get("test_centres", ()))
        return Area(**d)
    except (ValueError, TypeError, KeyError) as e:
        raise ValueError(f"{path}: not an area definition ({e})") from None


def find_area(root: Union[str, os.PathLike], folder: str = "synth") -> Optional[Area]:
    """The Area defined by ``root/folder/area.json``, or None where there is none."""
    path = Path(root) / folder / "area.json"
    return load_area(path) if path.is_file() else None
