"""``python -m minkunext`` (also what ``torchrun -m minkunext train ...`` runs)."""
import sys

from .cli import main

sys.exit(main())
