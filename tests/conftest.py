"""Fixtures for the whole suite."""
from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _planner_judges_as_on_a_machine_without_a_gpu(monkeypatch):
    """The planner's default speed table follows the GPU the process runs on (``speed_h200.json`` on an H200);
    tests that rely on the default judge with the H100 table, as on CI, whatever GPU this machine has. A test of
    the GPU-following choice patches ``_current_card`` itself."""
    from qwam_hf.plan import latency

    monkeypatch.setattr(latency, "_current_card", lambda: None)
