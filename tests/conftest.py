"""`python -m pytest -m quick tests`: the method's own tests, for a student who wants to see that the math
holds. They pin each equation against a closed form or an independent float64 reference step, and run the
trainers for a few updates (reproducible, resumable); the slower rest (datasets, the grid, the result
pages, the repository) runs in the full suite."""
import os

import pytest

QUICK = {"test_td3bc_pp.py", "test_bear_pp.py", "test_reference_td3bc_pp.py", "test_reference_bear_pp.py",
         "test_defaults.py"}
NOT_QUICK = {"test_bad_inputs_exit_2_with_one_line"}  # a subprocess per bad input: the slowest, and no math


def pytest_configure(config):
    config.addinivalue_line("markers", "quick: the math and the short runs (README's quick test command)")


def pytest_collection_modifyitems(items):
    for item in items:
        if os.path.basename(str(item.fspath)) in QUICK and item.originalname not in NOT_QUICK:
            item.add_marker(pytest.mark.quick)
