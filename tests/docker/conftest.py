"""The parsed compose file, shared by the compose tests."""

from __future__ import annotations

from typing import Any

import pytest
import yaml

from tests.docker.helpers import COMPOSE_FILE


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE_FILE.read_text())
    assert isinstance(data, dict)
    return data
