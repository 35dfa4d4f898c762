"""Training tuples (positives / non-negatives per training submap) for both protocols, stored
in a safe format of our own (npz without pickled objects), and import / export of the released
pickle formats through the restricted unpickler."""
from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Union

import numpy as np
from scipy.spatial import cKDTree

from ...atomic import atomic_write_bytes
from ..safe_pickle import dump, safe_load
from .areas import Area, get_area
from .layout import PathLike, in_test_region, list_runs, read_locations, submap_path
from .protocols import PROTOCOL_POSITIVE_RADIUS, PROTOCOLS
from .sensors import protocol_sensors, select_runs, sensor_area
from ...files import require_file


class TrainingTuple:
    """A MinkLoc-style training record (id, timestamp, rel_scan_filepath, positives,
    non_negatives, position), rebuilt from its pickled attributes only."""

    _FIELDS = ("id", "timestamp", "rel_scan_filepath", "positives", "non_negatives", "position")

    def __init__(self, id: int = 0, timestamp: int = 0, rel_scan_filepath: str = "",
                 positives=None, non_negatives=None, position=None):
        self.id, self.timestamp, self.rel_scan_filepath = id, timestamp, rel_scan_filepath
        self.positives = np.asarray(positives if positives is not None else [], dtype=np.int64)
        self.non_negatives = np.asarray(non_negatives if non_negatives is not None else [],
                                        dtype=np.int64)
        self.position = np.asarray(position if position is not None else [0.0, 0.0])

    def __setstate__(self, state: Dict[str, Any]) -> None:
        if not isinstance(state, dict):
            raise pickle.UnpicklingError("TrainingTuple: expected an attribute dict")
        self.__init__(**{k: state.get(k) for k in self._FIELDS if k in state})


def _csr(lists: Sequence[np.ndarray]):
    indptr = np.zeros(len(lists) + 1, dtype=np.int64)
    indptr[1:] = np.cumsum([len(x) for x in lists])
    indices = np.concatenate([np.asarray(x, np.int64) for x in lists]) if lists else np.zeros(0, np.int64)
    return indptr, indices


@dataclass
class TrainingSet:
    """Training submaps with their positives and non-negatives (CSR arrays of indices)."""

    paths: List[str]
    timestamps: List[str]
    positions: np.ndarray  # [N, 2] northing, easting
    pos_indptr: np.ndarray
    pos_indices: np.ndarray
    nn_indptr: np.ndarray
    nn_indices: np.ndarray

    def __len__(self) -> int:
        return len(self.paths)

    def positives(self, i: int) -> np.ndarray:
        return self.pos_indices[self.pos_indptr[i]:self.pos_indptr[i + 1]]

    def non_negatives(self, i: int) -> np.ndarray:
        return self.nn_indices[self.nn_indptr[i]:self.nn_indptr[i + 1]]

    def save(self, path: PathLike) -> None:
        """npz (no pickled objects), written atomically."""
        import io
        buf = io.BytesIO()
        np.savez_compressed(buf, paths=np.array(self.paths, dtype=str),
                            timestamps=np.array(self.timestamps, dtype=str),
                            positions=self.positions, pos_indptr=self.pos_indptr,
                            pos_indices=self.pos_indices, nn_indptr=self.nn_indptr,
                            nn_indices=self.nn_indices)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: PathLike) -> "TrainingSet":
        path = require_file(path, "training tuples")
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(list(map(str, z["paths"])), list(map(str, z["timestamps"])),
                           z["positions"], z["pos_indptr"], z["pos_indices"], z["nn_indptr"],
                           z["nn_indices"])
        except (KeyError, ValueError, OSError) as e:
            raise ValueError(f"{path}: not a minkunext training-tuple file ({e})") from None

    def subset(self, keep: Sequence[int]) -> "TrainingSet":
        """The submaps ``keep`` (indices, in the given order) with their positives and
        non-negatives among them, renumbered."""
        keep = np.asarray(keep, np.int64).reshape(-1)
        if len(np.unique(keep)) != len(keep):
            raise ValueError("keep: repeated submap indices")
        if len(keep) and (keep.min() < 0 or keep.max() >= len(self)):
            raise ValueError(f"keep: indices must lie in [0, {len(self)}), got "
                             f"[{keep.min()}, {keep.max()}]")
        new = np.full(len(self), -1, np.int64)
        new[keep] = np.arange(len(keep))

        def remap(ids: np.ndarray) -> np.ndarray:
            ids = new[ids]
            return np.sort(ids[ids >= 0])

        return TrainingSet.from_lists(
            [self.paths[i] for i in keep], [self.timestamps[i] for i in keep],
            self.positions[keep].reshape(-1, 2), [remap(self.positives(i)) for i in keep],
            [remap(self.non_negatives(i)) for i in keep])

    @classmethod
    def from_lists(cls, paths, timestamps, positions, positives, non_negatives) -> "TrainingSet":
        pi, px = _csr(positives)
        ni, nx = _csr(non_negatives)
        return cls(list(paths), list(timestamps), np.asarray(positions, np.float64), pi, px, ni, nx)


def area_training_tuples(root: PathLike, area: Union[str, Area], positive_radius=None,
                         sensor: Optional[str] = None) -> TrainingSet:
    """Tuples of one area's training part: every submap of its training runs (only those of
    ``sensor`` if given) outside the test rectangles; positives within the positive radius
    (itself excluded), non-negatives within the non-negative radius (itself included), as the
    released generators do."""
    area = get_area(area)
    if area.train_dir is None:
        raise ValueError(f"area {area.name!r} has no training part")
    root = Path(root)
    runs = training_runs(root, area, sensor)
    paths, stamps, xy = [], [], []
    for run in runs:
        loc = read_locations(root / area.folder / run / area.train_csv)
        keep = ~in_test_region(area, loc.northing, loc.easting)
        for i in np.nonzero(keep)[0]:
            paths.append(submap_path(area, run, area.train_dir, loc.timestamps[i]))
            stamps.append(loc.timestamps[i])
            xy.append(loc.xy[i])
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    r_pos = area.positive_radius if positive_radius is None else positive_radius
    if len(xy):
        tree = cKDTree(xy)
        pos = tree.query_ball_point(xy, r=r_pos)
        nn = tree.query_ball_point(xy, r=area.non_negative_radius)
    else:
        pos, nn = [], []
    positives = [np.array(sorted(set(p) - {i}), np.int64) for i, p in enumerate(pos)]
    non_negatives = [np.array(sorted(n), np.int64) for n in nn]
    return TrainingSet.from_lists(paths, stamps, xy, positives, non_negatives)


def training_runs(root: PathLike, area: Union[str, Area],
                  sensor: Optional[str] = None) -> List[str]:
    """The runs an area's training part is built from: every run present (the last one left
    out where the area says so), only those of ``sensor`` if given."""
    area = get_area(area)
    runs = list_runs(Path(root), area)
    if area.drop_last_train_run and runs:
        runs = runs[:-1]
    return select_runs(area, runs, sensor)


def build_training_tuples(root: PathLike, protocol: str = "baseline") -> TrainingSet:
    """Tuples of a protocol: ``baseline`` (Oxford, positives within 10 m) or ``refined`` (Oxford
    + University, Residential training parts as one combined set with positives within 12.5 m
    for every element, Oxford's included, as the released ``generate_training_tuples_refine``);
    indices are global, positives never cross areas."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: unknown {protocol!r}, expected one of {sorted(PROTOCOLS)}")
    radius = PROTOCOL_POSITIVE_RADIUS[protocol]
    return concat_training_sets([area_training_tuples(root, name, radius)
                                 for name in PROTOCOLS[protocol]])


def concat_training_sets(parts: Sequence[TrainingSet]) -> TrainingSet:
    paths, stamps, xy, pos, nn, offset = [], [], [], [], [], 0
    for t in parts:
        paths += t.paths
        stamps += t.timestamps
        xy.append(t.positions)
        pos += [t.positives(i) + offset for i in range(len(t))]
        nn += [t.non_negatives(i) + offset for i in range(len(t))]
        offset += len(t)
    xy = np.concatenate(xy) if xy else np.zeros((0, 2))
    return TrainingSet.from_lists(paths, stamps, xy, pos, nn)


def export_pointnetvlad_pickle(ts: TrainingSet, path: PathLike) -> None:
    """PointNetVLAD's dict-of-dicts: i -> {'query', 'positives', 'negatives'} (negatives are all
    submaps outside the non-negative radius)."""
    everything = np.arange(len(ts))
    out = {}
    for i in range(len(ts)):
        neg = np.setdiff1d(everything, ts.non_negatives(i), assume_unique=True)
        out[i] = {"query": ts.paths[i], "positives": ts.positives(i).tolist(),
                  "negatives": neg.tolist()}
    dump(out, path)


class _MinkLocPickler(pickle._Pickler):
    """Writes our TrainingTuple records as MinkLoc's ``datasets.base_datasets.TrainingTuple``."""

    def save_global(self, obj, name=None):
        if obj is TrainingTuple:
            self.save("datasets.base_datasets")
            self.save("TrainingTuple")
            self.write(pickle.STACK_GLOBAL)
            self.memoize(obj)
            return
        super().save_global(obj, name)


def export_minkloc_pickle(ts: TrainingSet, path: PathLike) -> None:
    """MinkLoc-style dict i -> TrainingTuple(id, timestamp, rel_scan_filepath, positives,
    non_negatives, position), loadable by the released training code."""
    import io
    records = {}
    for i in range(len(ts)):
        try:
            stamp = int(ts.timestamps[i])
        except ValueError:
            stamp = ts.timestamps[i]
        records[i] = TrainingTuple(i, stamp, ts.paths[i], ts.positives(i).copy(),
                                   ts.non_negatives(i).copy(), ts.positions[i].copy())
    buf = io.BytesIO()
    _MinkLocPickler(buf, protocol=4).dump(records)
    atomic_write_bytes(path, buf.getvalue())


def import_training_pickle(path: PathLike) -> TrainingSet:
    """Read a PointNetVLAD dict-of-dicts or MinkLoc-style TrainingTuple pickle (restricted)."""
    path = Path(path)
    obj = safe_load(path, allow_numpy=True, records={"TrainingTuple": TrainingTuple})
    if not isinstance(obj, dict) or not obj:
        raise ValueError(f"{path}: expected a non-empty dict index -> record")
    keys = sorted(obj)
    if keys != list(range(len(keys))):
        raise ValueError(f"{path}: record indices are not 0..{len(keys) - 1}")
    first = obj[keys[0]]
    paths, stamps, xy, pos, nn = [], [], [], [], []
    if isinstance(first, TrainingTuple):
        for k in keys:
            t = obj[k]
            if not isinstance(t, TrainingTuple):
                raise ValueError(f"{path}: record {k} is not a TrainingTuple")
            paths.append(str(t.rel_scan_filepath))
            stamps.append(str(t.timestamp))
            xy.append(np.asarray(t.position, np.float64)[:2])
            pos.append(np.sort(t.positives))
            nn.append(np.sort(t.non_negatives))
    elif isinstance(first, dict):
        everything = np.arange(len(keys))
        for k in keys:
            r = obj[k]
            if not isinstance(r, dict) or not {"query", "positives", "negatives"} <= set(r):
                raise ValueError(f"{path}: record {k}: expected query/positives/negatives")
            paths.append(str(r["query"]))
            stamps.append(Path(str(r["query"])).stem)
            xy.append([r.get("northing", np.nan), r.get("easting", np.nan)])
            pos.append(np.sort(np.asarray(r["positives"], np.int64)))
            nn.append(np.setdiff1d(everything, np.asarray(r["negatives"], np.int64)))
    else:
        raise ValueError(f"{path}: records are {type(first).__name__}, expected dict or TrainingTuple")
    return TrainingSet.from_lists(paths, stamps, np.asarray(xy, np.float64).reshape(-1, 2), pos, nn)


def sensor_protocol(root, area: Union[str, Area], protocol: str):
    """(training set, evaluation area) of a sensor protocol on one area: training tuples of
    the training sensor's runs (outside the test rectangles, as always), and the area
    restricted to the test sensor's runs for :func:`build_evaluation_sets` / ``evaluate_area``."""
    train_sensor, test_sensor = protocol_sensors(protocol)
    area = get_area(area)
    present = list_runs(root, area, area.test_runs)
    evaluation = sensor_area(area, test_sensor, present)
    return area_training_tuples(root, area, sensor=train_sensor), evaluation


__all__ = ["TrainingSet", "TrainingTuple", "build_training_tuples", "area_training_tuples",
           "PROTOCOLS", "PROTOCOL_POSITIVE_RADIUS", "sensor_protocol", "export_pointnetvlad_pickle",
           "export_minkloc_pickle", "import_training_pickle", "concat_training_sets",
           "training_runs"]
