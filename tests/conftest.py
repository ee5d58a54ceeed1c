"""Fixtures shared by the test modules: the packaged parameters and a simulator built from
them (module-scoped: one per test module, never shared state between modules)."""

import pytest

from mjdrift.params import load_params
from mjdrift.sim.simulator import Simulator


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def sim(params):
    return Simulator(params)
