"""The ``kernels`` fixture: a test on both implementations of the lidar loops."""

from __future__ import annotations

import pytest

from tacocc_prep.lidar import compiled as numba_switch


@pytest.fixture(params=[False, True], ids=["numpy", "numba"])
def kernels(request, monkeypatch):
    """Runs a test on both implementations of the lidar loops: numpy and the numba loops
    (numba, a dependency of the prep extra: its absence fails the numba run, it does not skip it)."""
    if request.param:
        assert numba_switch.AVAILABLE, "numba does not import"
    monkeypatch.setattr(numba_switch, "AVAILABLE", request.param)
    return request.param
