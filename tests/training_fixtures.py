"""A small benchmark-layout area for training tests: 3 runs along one street, each place a shared
street-like cloud plus per-run noise (learnable), the far end as the test rectangle."""
from pathlib import Path

import numpy as np

from minkunext.data.pnv import Area, Locations, write_locations, write_submap
from minkunext.data.toy import street_batch


def toy_training_area(root: Path, runs: int = 3, per_run: int = 10, spacing: float = 6.0,
                      seed: int = 0) -> Area:
    rng = np.random.default_rng(seed)
    area = Area(name="toytrain", folder="toytrain", test_runs=None, test_dir="test",
                test_csv="test.csv", train_dir="train", train_csv="train.csv",
                test_centres=((0.0, (per_run - 1) * spacing),), test_half_size=1.5 * spacing,
                positive_radius=4.0, non_negative_radius=15.0)
    places = street_batch(per_run, 4096, seed=seed)
    for r in range(runs):
        for sub in ("test", "train"):
            east = np.arange(per_run) * spacing + rng.normal(0, 0.5, per_run)
            north = rng.normal(0, 0.5, per_run)
            stamps = [str(1000 * r + i) for i in range(per_run)]
            write_locations(root / "toytrain" / f"run{r}" / f"{sub}.csv",
                            Locations(stamps, north, east))
            for i, s in enumerate(stamps):
                cloud = places[i] + rng.normal(0, 0.02, places[i].shape)
                write_submap(root / "toytrain" / f"run{r}" / sub / f"{s}.bin", np.clip(cloud, -1, 1))
    return area
