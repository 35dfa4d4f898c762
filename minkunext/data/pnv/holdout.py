"""A validation split held out of an area's training part: rectangles of the test rectangles'
size, disjoint from them and from each other, whose training submaps are left out of training
and are the validation queries, each run's against the other training runs' submaps within the
eval radius of the rectangles. Validation never sees a test run's submap, and the held-out
places are never trained on."""
from __future__ import annotations

from dataclasses import replace
from typing import Optional, Tuple, Union

import numpy as np

from ...choices import HOLDOUT_DATABASES
from .areas import Area, get_area
from .layout import PathLike
from .tuples import TrainingSet, area_training_tuples, training_runs

Centres = Tuple[Tuple[float, float], ...]


def holdout_centres(root: PathLike, area: Union[str, Area], fraction: float,
                    sensor: Optional[str] = None) -> Centres:
    """Centres of held-out rectangles (the area's ``test_half_size``) holding at least
    ``fraction`` of the training submaps: the rectangle centred on a training submap that holds
    the most of them, overlapping no test rectangle and no rectangle taken before, then the
    next, until the fraction is reached."""
    area = get_area(area)
    if area.train_dir is None:
        raise ValueError(f"area {area.name!r} has no training part to hold a validation split "
                         "out of")
    if not 0 < fraction < 1:
        raise ValueError(f"holdout fraction: expected a number in (0, 1), got {fraction!r}")
    xy = np.asarray(area_training_tuples(root, area, sensor=sensor).positions).reshape(-1, 2)
    if len(xy) == 0:
        raise ValueError(f"area {area.name!r}: no training submaps outside its test rectangles")
    h = area.test_half_size
    counts = np.array([np.count_nonzero((np.abs(xy[:, 0] - c[0]) < h) &
                                        (np.abs(xy[:, 1] - c[1]) < h)) for c in xy])
    free = np.ones(len(xy), bool)  # centres whose rectangle overlaps none taken
    for t in area.test_centres:
        free &= ~((np.abs(xy[:, 0] - t[0]) < 2 * h) & (np.abs(xy[:, 1] - t[1]) < 2 * h))
    held, kept = 0, []
    while held < fraction * len(xy) and free.any():
        i = int(np.argmax(np.where(free, counts, -1)))  # the first of equal counts
        c = xy[i]
        kept.append((float(c[0]), float(c[1])))
        held += counts[i]
        free &= ~((np.abs(xy[:, 0] - c[0]) < 2 * h) & (np.abs(xy[:, 1] - c[1]) < 2 * h))
    if held < fraction * len(xy):
        raise ValueError(f"area {area.name!r}: rectangles of half size {h:g} m outside the test "
                         f"rectangles hold only {100 * held / len(xy):.1f} % of the training "
                         f"submaps; ask a holdout fraction below {held / len(xy):.2f}")
    return tuple(kept)


def holdout_split(root: PathLike, area: Union[str, Area], fraction: float = 0.1,
                  sensor: Optional[str] = None, database: str = "near"
                  ) -> Tuple[TrainingSet, Area]:
    """(training tuples without the held-out rectangles, the validation area ``<area>-holdout``:
    the training submaps of those rectangles on the training runs of ``sensor`` (or of every
    sensor) as queries, against the training submaps of the other runs within the eval radius
    of the rectangles (``database="near"``) or all of them (``"all"``: harder, as the test
    database spans the whole area, and slower))."""
    if database not in HOLDOUT_DATABASES:
        raise ValueError(f"holdout database: expected one of {HOLDOUT_DATABASES}, got "
                         f"{database!r}")
    area = get_area(area)
    centres = holdout_centres(root, area, fraction, sensor)
    ts = area_training_tuples(root, replace(area, test_centres=area.test_centres + centres),
                              sensor=sensor)
    runs = training_runs(root, area, sensor)
    if len(runs) < 2:
        raise ValueError(f"area {area.name!r}: a validation split needs 2 training runs, found "
                         f"{len(runs)}")
    val = replace(area, name=f"{area.name}-holdout", test_runs=tuple(runs),
                  test_dir=area.train_dir, test_csv=area.train_csv, test_centres=centres,
                  all_queries=False,
                  database_margin=area.eval_radius if database == "near" else None)
    return ts, val


__all__ = ["holdout_centres", "holdout_split"]
