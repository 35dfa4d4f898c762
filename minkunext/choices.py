"""Names the command line offers whose registries live in modules that import PyTorch: known
here without importing it, so that ``minkunext --help`` stays fast. Each list is the one the
registry uses, or is checked against it by a test."""
from __future__ import annotations

from typing import Tuple

# embedding precisions (minkunext.embedding uses this list)
PRECISIONS: Tuple[str, ...] = ("fp32", "bf16", "auto")
# training presets: the keys of minkunext.training.config.PRESETS (tests/test_cli_help.py)
TRAIN_PRESETS: Tuple[str, ...] = ("baseline", "refined", "demo", "tiny")
# validation databases of a held-out split (minkunext.data.pnv.holdout uses this list)
HOLDOUT_DATABASES: Tuple[str, ...] = ("near", "all")
