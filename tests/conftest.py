import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import stages  # noqa: E402
from ws_harness import make_sink  # noqa: E402,F401  (the websocket sink fixture, for every test file)

stages.register_all()

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def repo() -> Path:
    return REPO
