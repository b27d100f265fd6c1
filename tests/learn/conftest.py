import pytest


@pytest.fixture(autouse=True)
def _learn_tests_on_one_thread(one_thread):
    """Every learn test: tiny graphs (the fixture is in tests/conftest.py)."""
