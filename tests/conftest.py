"""Shared test settings: tests that read the team's real data in ../shared/data (real video,
trajectories, the MOT reference) carry the marker `shared_data` and are skipped, saying so,
on a machine where that folder is absent; everything else runs everywhere."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "shared_data: reads the real data in ../shared/data (skipped when absent)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if SHARED_DATA.is_dir():
        return
    skip = pytest.mark.skip(reason=f"the shared real data folder {SHARED_DATA} is not here")
    for item in items:
        if "shared_data" in item.keywords:
            item.add_marker(skip)
