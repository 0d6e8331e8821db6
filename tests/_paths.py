"""Where the development data lives: ``../shared`` beside the repository (as in CI), or
``$IPFN_SHARED``."""

import os
from pathlib import Path

SHARED = Path(os.environ.get("IPFN_SHARED", Path(__file__).resolve().parents[2] / "shared"))
