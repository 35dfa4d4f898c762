"""The synthetic town's configuration and its named presets (the ``synth --preset`` choices)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple, Union


@dataclass(frozen=True)
class SynthConfig:
    blocks: int = 2
    runs: int = 5
    sensor: str = "spinning"  # or "pushbroom"
    beams: int = 32
    azimuths: int = 720
    scan_spacing: float = 2.0  # metres between kept scans of the spinning sensor
    line_spacing: float = 0.2  # metres between push-broom scan lines (50 Hz at 10 m/s)
    test_spacing: float = 20.0
    train_spacing: float = 10.0
    length: float = 20.0
    crop: float = 25.0
    change: float = 1.0  # how much the scene changes between runs (0 = identical)
    moving: int = 12
    seed: int = 0
    sensors: Tuple[str, ...] = ()  # sensor of each run, cycled; empty: every run ``sensor``
    # the submap frame's scale rule: "max" (each submap's own extent, the released benchmark's
    # rule) or "crop" (the crop radius: one metric cell size for every submap and sensor)
    frame_scale: Union[str, float] = "max"


PRESETS: Dict[str, SynthConfig] = {
    "tiny": SynthConfig(blocks=1, runs=3, beams=16, azimuths=1024, scan_spacing=2.0,
                        test_spacing=20.0, train_spacing=20.0, moving=4),
    # training submaps every 2.5 m (test every 20 m): four times the training data of 10 m, for
    # a better demo model at a little more preprocessing (docs/performance-notes.md)
    "demo": SynthConfig(blocks=2, runs=5, beams=32, azimuths=720, scan_spacing=2.5,
                        train_spacing=2.5),
    "full": SynthConfig(blocks=6, runs=20, beams=64, azimuths=1800, scan_spacing=1.0),
    # enough queries to tell methods apart, and runs of both sensors (two of each in turn, so
    # that each sensor drives both directions) for the cross-sensor protocols; training
    # submaps every 5 m: at 10 m the training set, not the network, held recall (docs/results.md)
    "bench": SynthConfig(blocks=6, runs=16, beams=32, azimuths=720, scan_spacing=4.0,
                         train_spacing=5.0,
                         sensors=("spinning", "spinning", "pushbroom", "pushbroom")),
}
