"""6-DoF pose of a query scan against its matched map submaps: a coarse yaw + translation sweep
(bird's-eye occupancy cross-correlated by FFT at ``num_yaws`` headings), then GICP registration
with ``small-gicp`` (the ``refine`` extra) from the best few hypotheses, scored by fitness (the
share of query points with a map point within ``inlier_distance``) and inlier RMSE. A candidate
whose best fitness is below ``min_fitness`` is a failed registration, and the next candidate match
is tried."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple

import numpy as np

log = logging.getLogger(__name__)


def _small_gicp():
    try:
        import small_gicp
    except ImportError:
        raise ImportError("6-DoF refinement needs 'small-gicp' "
                          "(pip install 'minkunext[refine]')") from None
    return small_gicp


@dataclass(frozen=True)
class RefineOptions:
    """Parameters of the sweep and the registration (metres, radians)."""

    num_yaws: int = 36  # headings tried by the coarse sweep
    yaw_tries: int = 3  # best sweep hypotheses registered per candidate
    cell: float = 0.5  # bird's-eye cell of the sweep
    radius: float = 40.0  # points within this XY range of their origin enter the sweep
    max_offset: float = 20.0  # largest XY translation the sweep searches
    coarse_voxel: float = 0.5  # downsampling / correspondence distance of the first GICP pass
    coarse_distance: float = 2.0
    fine_voxel: float = 0.2  # and of the second pass
    fine_distance: float = 0.6
    max_iterations: int = 40
    inlier_distance: float = 0.3  # a query point with a map point this close is an inlier
    min_fitness: float = 0.4  # below this a registration has failed
    num_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("cell", "radius", "max_offset", "coarse_voxel", "coarse_distance",
                     "fine_voxel", "fine_distance", "inlier_distance"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        for name in ("num_yaws", "yaw_tries", "max_iterations", "num_threads"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v > 0):
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if not 0.0 <= self.min_fitness <= 1.0:
            raise ValueError(f"min_fitness: expected a share in [0, 1], got {self.min_fitness!r}")


@dataclass
class Refinement:
    """The registration of a query against one candidate: ``transform`` [4, 4] maps query points
    into the candidate's frame, ``pose`` [4, 4] into the world (candidate pose @ transform)."""

    transform: np.ndarray
    pose: np.ndarray
    fitness: float
    rmse: float
    candidate: int = 0
    yaw_init: float = 0.0
    ok: bool = False
    tried: List[Tuple[int, float]] = field(default_factory=list)  # (candidate, fitness) in order
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"ok": bool(self.ok), "candidate": int(self.candidate),
                "fitness": round(float(self.fitness), 4),
                "rmse": round(float(self.rmse), 4) if np.isfinite(self.rmse) else None,
                "yaw_init_deg": round(float(np.degrees(self.yaw_init)), 2),
                "pose": np.round(self.pose, 6).tolist(),
                "transform": np.round(self.transform, 6).tolist(),
                "tried": [[int(c), round(float(f), 4)] for c, f in self.tried],
                "seconds": round(float(self.seconds), 4)}


def _checked(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"{name}: expected points [N, 3+], got shape {pts.shape}")
    pts = pts[:, :3]
    if len(pts) < 10:
        raise ValueError(f"{name}: {len(pts)} points (empty or nearly empty cloud)")
    if not np.isfinite(pts).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    return np.ascontiguousarray(pts)


def yaw_matrix(yaw: float, tx: float = 0.0, ty: float = 0.0) -> np.ndarray:
    """A 4x4 rotation by ``yaw`` radians about z with an XY translation."""
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = [tx, ty]
    return m


def _structure(xyz: np.ndarray, cell: float) -> np.ndarray:
    """XY of the points standing above the ground (the ground carries no heading), one a
    ``cell / 2`` voxel."""
    from ..data.preprocess import ground_mask
    from ..keys import cell_keys
    _, first = np.unique(cell_keys(np.floor(xyz / (cell / 2)).astype(np.int64)), return_index=True)
    xyz = xyz[first]
    try:
        keep = ~ground_mask(xyz)
    except (ValueError, np.linalg.LinAlgError):
        keep = np.ones(len(xyz), bool)
    pts = xyz[keep] if keep.sum() >= 10 else xyz
    return pts[:, :2]


def _bev(xy: np.ndarray, size: int, cell: float) -> np.ndarray:
    idx = np.floor(xy / cell).astype(np.int64) + size // 2
    ok = np.all((idx >= 0) & (idx < size), axis=1)
    grid = np.bincount(idx[ok, 0] * size + idx[ok, 1], minlength=size * size)
    return np.log1p(grid.reshape(size, size).astype(np.float64))


class _Cloud:
    """A checked cloud with what the sweep and the GICP passes derive from it, each made once
    (a query tried against several candidates is prepared once)."""

    def __init__(self, points, name: str, options: RefineOptions):
        self.xyz, self.options, self._made = _checked(points, name), options, {}

    @classmethod
    def of(cls, points, name: str, options: RefineOptions) -> "_Cloud":
        return points if isinstance(points, cls) else cls(points, name, options)

    def structure(self) -> np.ndarray:
        if "xy" not in self._made:
            self._made["xy"] = _structure(self.xyz, self.options.cell)
        return self._made["xy"]

    def gicp(self, voxel: float):
        """(small-gicp cloud, its KdTree, its points [M, 3], a scipy KD-tree of them)."""
        if voxel not in self._made:
            from scipy.spatial import cKDTree
            pc, tree = _small_gicp().preprocess_points(self.xyz, voxel,
                                                       num_threads=self.options.num_threads)
            pts = np.asarray(pc.points())[:, :3]
            self._made[voxel] = (pc, tree, pts, cKDTree(pts))
        return self._made[voxel]


def yaw_sweep(query, target, options: RefineOptions = RefineOptions()
              ) -> List[Tuple[float, float, float, float]]:
    """Coarse hypotheses (score, yaw, tx, ty), best first, one per heading: the query's
    bird's-eye occupancy rotated by each of ``num_yaws`` headings and cross-correlated with the
    target's over XY shifts up to ``max_offset``."""
    o = options
    q = _Cloud.of(query, "query", o).structure()
    t = _Cloud.of(target, "target", o).structure()
    q = q[np.linalg.norm(q, axis=1) <= o.radius]
    t = t[np.linalg.norm(t, axis=1) <= o.radius + o.max_offset]
    # circular correlation without wrap-around for shifts up to max_offset
    size = int(2 ** np.ceil(np.log2(2 * (o.radius + o.max_offset) / o.cell + 2)))
    tbev = _bev(t, size, o.cell)
    tgrid, tenergy = np.fft.rfft2(tbev), float((tbev ** 2).sum())
    reach = int(np.ceil(o.max_offset / o.cell))
    shifts = np.r_[0:reach + 1, size - reach:size]
    out = []
    for yaw in np.arange(o.num_yaws) * (2 * np.pi / o.num_yaws):
        c, s = np.cos(yaw), np.sin(yaw)
        qg = _bev(q @ np.array([[c, s], [-s, c]]), size, o.cell)
        corr = np.fft.irfft2(tgrid * np.conj(np.fft.rfft2(qg)), s=(size, size))
        win = corr[np.ix_(shifts, shifts)]
        i, j = np.unravel_index(int(np.argmax(win)), win.shape)
        di, dj = shifts[i], shifts[j]
        di, dj = (di - size if di > size // 2 else di), (dj - size if dj > size // 2 else dj)
        norm = np.sqrt(float((qg ** 2).sum()) * tenergy)
        out.append((float(win[i, j] / max(norm, 1e-12)), float(yaw), di * o.cell, dj * o.cell))
    return sorted(out, key=lambda h: -h[0])


def _fitness(tree, source: np.ndarray, transform: np.ndarray, inlier: float) -> Tuple[float, float]:
    moved = source @ transform[:3, :3].T + transform[:3, 3]
    d, _ = tree.query(moved, distance_upper_bound=inlier)
    hit = np.isfinite(d)
    fit = float(hit.mean())
    rmse = float(np.sqrt(np.mean(d[hit] ** 2))) if hit.any() else float("inf")
    return fit, rmse


def register(query, target, init: Optional[np.ndarray] = None,
             options: RefineOptions = RefineOptions()) -> Refinement:
    """Register the metric ``query`` scan to the metric ``target`` cloud: from ``init`` [4, 4]
    when given, else from the best ``yaw_tries`` hypotheses of :func:`yaw_sweep`, each through a
    coarse GICP pass; the best of those goes through the fine pass (``pose`` equals ``transform``
    here)."""
    sg = _small_gicp()
    t0 = time.perf_counter()
    o = options
    q, t = _Cloud.of(query, "query", o), _Cloud.of(target, "target", o)
    if init is not None:
        init = np.asarray(init, dtype=np.float64)
        if init.shape != (4, 4) or not np.isfinite(init).all():
            raise ValueError(f"init: expected a finite 4x4 transform, got shape {init.shape}")
        starts = [(init, float(np.arctan2(init[1, 0], init[0, 0])))]
    else:
        starts = [(yaw_matrix(y, tx, ty), y) for _, y, tx, ty in yaw_sweep(q, t, o)[:o.yaw_tries]]
    tc, tc_tree, _, tc_check = t.gicp(o.coarse_voxel)
    qc, _, qc_pts, _ = q.gicp(o.coarse_voxel)
    ranked = []  # every start through the coarse pass, scored at the coarse inlier distance
    for start, yaw in starts:
        r = sg.align(tc, qc, tc_tree, init_T_target_source=start, registration_type="GICP",
                     max_correspondence_distance=o.coarse_distance, num_threads=o.num_threads,
                     max_iterations=o.max_iterations)
        T = np.array(r.T_target_source)
        fit, _ = _fitness(tc_check, qc_pts, T, o.coarse_voxel)
        ranked.append((fit, T, yaw))
    _, T, yaw = max(ranked, key=lambda x: x[0])
    tf, tf_tree, _, tf_check = t.gicp(o.fine_voxel)
    qf, _, qf_pts, _ = q.gicp(o.fine_voxel)
    r = sg.align(tf, qf, tf_tree, init_T_target_source=T, registration_type="GICP",
                 max_correspondence_distance=o.fine_distance, num_threads=o.num_threads,
                 max_iterations=o.max_iterations)
    T = np.array(r.T_target_source)
    fit, rmse = _fitness(tf_check, qf_pts, T, o.inlier_distance)
    best = Refinement(T, T, fit, rmse, yaw_init=yaw, ok=fit >= o.min_fitness)
    best.seconds = time.perf_counter() - t0
    best.tried = [(0, best.fitness)]
    return best


def refine_pose(query, candidates: Sequence, options: RefineOptions = RefineOptions()
                ) -> Refinement:
    """Metric pose of ``query`` from its ranked candidate matches, each (metric points in the
    submap's frame, submap pose [4, 4] to the world) or a callable returning that (loaded only
    when reached): the first candidate whose registration reaches ``min_fitness`` gives the
    pose; when none does, the best one is returned with ``ok=False``. A candidate that cannot be
    loaded (FileNotFoundError / ValueError) is skipped with a warning."""
    if not len(candidates):
        raise ValueError("candidates: no candidate match to register against")
    _small_gicp()
    t0 = time.perf_counter()
    query = _Cloud.of(query, "query", options)
    tried, best, unloaded = [], None, []
    for k, item in enumerate(candidates):
        if callable(item):
            try:
                item = item()
            except (FileNotFoundError, ValueError) as e:
                log.warning("candidate %d: %s", k, e)
                unloaded.append(f"candidate {k}: {e}")
                continue
        points, pose = item
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"candidate {k}: expected a finite 4x4 pose, got shape {pose.shape}")
        try:
            r = register(query, points, options=options)
        except ValueError as e:  # the candidate's cloud (the query was checked above)
            log.warning("candidate %d: %s", k, e)
            tried.append((k, 0.0))
            continue
        r.candidate, r.pose = k, pose @ r.transform
        tried.append((k, r.fitness))
        if best is None or r.fitness > best.fitness:
            best = r
        if r.ok:
            break
        log.info("candidate %d: registration failed (fitness %.3f < %.3f), trying the next",
                 k, r.fitness, options.min_fitness)
    if best is None:
        raise ValueError("candidates: none has a usable point cloud"
                         + (f" ({unloaded[0]})" if unloaded else ""))
    best.tried, best.seconds = tried, time.perf_counter() - t0
    return best


def refine_against_submaps(query, submaps: Sequence, options: RefineOptions = RefineOptions()
                           ) -> Refinement:
    """:func:`refine_pose` of a metric query scan against ranked matched map submap files
    (``<run>/<subdir>/<stamp>.bin``), registered on their runs' anchors
    (:mod:`minkunext.data.anchors`); ``candidate`` indexes ``submaps``."""
    from ..data.anchors import anchor_of_submap
    cache: dict = {}
    return refine_pose(query, [lambda f=f: anchor_of_submap(f, cache) for f in submaps], options)


def refine_results(place_map, results: Sequence, options: RefineOptions = RefineOptions(),
                   fmt: Optional[str] = None) -> List[Refinement]:
    """Refine each :class:`~minkunext.mapping.localize.Localization` of raw metric query files
    against its matches' anchors; adds the time to its ``timings['refine']``."""
    from ..data.readers import read_points
    out = []
    for res in results:
        pts = read_points(res.query, fmt)
        try:
            r = refine_against_submaps(pts, [place_map.source_path(m.index) for m in res.matches],
                                       options)
        except ValueError as e:
            raise ValueError(f"{res.query}: refinement: {e}") from None
        res.timings["refine"] = r.seconds
        out.append(r)
    return out


def refinement_line(r: Refinement) -> str:
    """One line: the refined world pose (x, y, z, yaw), fitness, RMSE and the match used."""
    x, y, z = r.pose[:3, 3]
    yaw = np.degrees(np.arctan2(r.pose[1, 0], r.pose[0, 0]))
    state = "ok" if r.ok else "FAILED (best shown)"
    return (f"refined {state}: x {x:.2f} y {y:.2f} z {z:.2f} m, yaw {yaw:.1f} deg; fitness "
            f"{r.fitness:.3f}, inlier RMSE {r.rmse:.3f} m; match rank {r.candidate + 1} "
            f"({len(r.tried)} tried)")


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> Tuple[float, float]:
    """(translation error in metres, rotation error in degrees) between two 4x4 poses."""
    d = np.linalg.inv(np.asarray(truth, float)) @ np.asarray(estimate, float)
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(d[:3, 3])), float(angle)
