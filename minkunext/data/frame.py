"""The submap frame: the one definition of how metric points around a place become a
benchmark-style submap (crop, ground removal, point count, normalisation). ``prepare``,
``embed --raw``, ``index`` and ``localize`` all go through a :class:`SubmapFrame`, and record its
parameters (:meth:`SubmapFrame.to_dict`) with what they write."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np

from .preprocess import ground_mask, normalise, voxel_downsample_exact
from ..files import require_file

SCALE_RULES = ("crop", "max")


@dataclass(frozen=True)
class SubmapFrame:
    """Metric points (z up, origin at the place: the sensor of a raw scan, the centre of a map
    submap) -> float64 [num_points, 3] in [-1, 1], zero mean.

    ``crop``: keep points with |x|, |y| <= crop metres (None: no crop). ``scale``: metres that
    map to 1 after centring: ``"crop"`` (the crop half-size: every submap of the frame has the
    same metric cell size), ``"max"`` (each submap's largest absolute coordinate, the released
    benchmark's rule: the metric cell size varies with the extent) or a number of metres.
    """

    crop: Optional[float] = 25.0
    remove_ground: bool = True
    ground_band: float = 0.25
    num_points: int = 4096
    scale: Union[str, float] = "crop"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.crop is not None and not (isinstance(self.crop, (int, float))
                                          and np.isfinite(self.crop) and self.crop > 0):
            raise ValueError(f"crop: expected a positive number of metres or None, got "
                             f"{self.crop!r}")
        if isinstance(self.scale, str):
            if self.scale not in SCALE_RULES:
                raise ValueError(f"scale: expected one of {SCALE_RULES} or metres, got "
                                 f"{self.scale!r}")
            if self.scale == "crop" and self.crop is None:
                raise ValueError("scale: 'crop' needs a crop radius (or give scale in metres)")
        elif not (isinstance(self.scale, (int, float)) and np.isfinite(self.scale)
                  and self.scale > 0):
            raise ValueError(f"scale: expected a positive number of metres, got {self.scale!r}")
        if isinstance(self.num_points, bool) or not (isinstance(self.num_points, (int, np.integer))
                                                     and self.num_points > 0):
            raise ValueError(f"num_points: expected a positive integer, got {self.num_points!r}")
        if not isinstance(self.remove_ground, (bool, np.bool_)):
            raise ValueError(f"remove_ground: expected true or false, got {self.remove_ground!r}")
        if (isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer))
                or self.seed < 0):
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if not (isinstance(self.ground_band, (int, float)) and np.isfinite(self.ground_band)
                and self.ground_band > 0):
            raise ValueError(f"ground_band: expected a positive number, got {self.ground_band!r}")

    @property
    def metres_per_unit(self) -> Optional[float]:
        """Metres that map to 1 in the normalised frame (None for the per-submap 'max' rule)."""
        if self.scale == "max":
            return None
        return float(self.crop if self.scale == "crop" else self.scale)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Metric points [N, 3+] -> float64 [num_points, 3] submap in [-1, 1], zero mean."""
        return self.scale_to_unit(self.select(points))

    def select(self, points: np.ndarray) -> np.ndarray:
        """The metric points [N, 3+] a submap is made of: xyz within the crop, ground removed
        (before the resampling and scaling of :meth:`scale_to_unit`)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points: expected shape [N, 3+], got {pts.shape}")
        xyz = pts[:, :3]
        if len(xyz) == 0:
            raise ValueError("points: empty cloud")
        if not np.isfinite(xyz).all():
            raise ValueError(f"points: {int((~np.isfinite(xyz).all(1)).sum())} points with NaN "
                             "or Inf (drop them first)")
        if self.crop is not None:
            xyz = xyz[(np.abs(xyz[:, 0]) <= self.crop) & (np.abs(xyz[:, 1]) <= self.crop)]
            if len(xyz) == 0:
                c = np.round(np.median(pts[:, :2], axis=0), 1).tolist()
                raise ValueError(f"points: none within the crop of {self.crop} m around the "
                                 f"origin (the cloud lies around x, y = {c}: the frame's origin "
                                 "is the sensor / place; centre the cloud or use crop=None)")
        if self.remove_ground:
            xyz = xyz[~ground_mask(xyz, self.ground_band, self.seed)]
        return xyz

    def scale_to_unit(self, xyz: np.ndarray) -> np.ndarray:
        """Selected metric points (:meth:`select`) -> the [num_points, 3] submap in [-1, 1]."""
        s = self.metres_per_unit
        if s is None:
            return normalise(voxel_downsample_exact(xyz, self.num_points, self.seed))
        return self._fixed_scale(xyz, s)

    def _fixed_scale(self, xyz: np.ndarray, s: float) -> np.ndarray:
        """Downsample, centre on the mean and divide by ``s``; points that would fall outside
        [-1, 1] (a cloud off-centre in its crop) are cut away around the mean and the cloud
        downsampled again."""
        for _ in range(8):
            sub = voxel_downsample_exact(xyz, self.num_points, self.seed)
            centred = (sub - sub.mean(0)) / s
            if np.abs(centred).max() <= 1.0:
                return centred
            keep = np.all(np.abs(xyz - sub.mean(0)) <= s * 0.98, axis=1)
            xyz = xyz[keep]
        raise ValueError(f"points: cannot fit {self.num_points} points within {s} m of their "
                         "mean (cloud too spread for this frame's scale)")

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SubmapFrame":
        """A frame from :meth:`to_dict`'s output; unknown keys are refused."""
        if not isinstance(d, Mapping):
            raise ValueError(f"frame: expected a mapping, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        extra = sorted(set(d) - known)
        if extra:
            raise ValueError(f"frame: unknown key(s) {extra}, expected some of {sorted(known)}")
        try:
            return cls(**dict(d))
        except TypeError as e:
            raise ValueError(f"frame: {e}") from None


def read_frame(path: Union[str, "os.PathLike"]) -> SubmapFrame:
    """The frame recorded in a file: a frame JSON, a ``prepare`` build record
    (``<subdir>.build.json``) or an ``embed`` .npz."""
    import os  # noqa: F401
    from pathlib import Path
    path = require_file(path, "frame file")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "frame" not in z:
                    raise ValueError("no 'frame' entry (embedded without --raw?)")
                d = json.loads(str(z["frame"]))
        else:
            d = json.loads(path.read_text())
        if isinstance(d, dict) and "options" in d and isinstance(d["options"], dict):
            d = d["options"]
        if isinstance(d, dict) and "frame" in d:
            d = d["frame"]
        return SubmapFrame.from_dict(d)
    except (ValueError, OSError, KeyError) as e:
        raise ValueError(f"{path}: no submap frame recorded there ({e})") from None


__all__ = ["SubmapFrame", "SCALE_RULES", "read_frame"]
