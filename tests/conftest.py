"""Shared test setup: make the repository's stage scripts importable (`import collect_sac`)
whatever directory pytest is started from."""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
