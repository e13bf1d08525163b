import os
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import stages  # noqa: E402
from ws_harness import make_sink  # noqa: E402,F401  (the websocket sink fixture, for every test file)

stages.register_all()

# The locator's table cache (bioai2d.locate.cache) goes to a folder of this test
# run, never the user's ~/.cache: tests build many films. Subprocesses inherit it.
os.environ.setdefault("BIOAI2D_CACHE_DIR", tempfile.mkdtemp(prefix="bioai2d-test-cache-"))

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def repo() -> Path:
    return REPO
