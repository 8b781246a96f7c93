import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "benchmarks: runs a benchmark script's --quick mode (real servers, seconds each)"
    )
