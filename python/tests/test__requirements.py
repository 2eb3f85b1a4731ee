"""Collected always: skips, naming them, when the package's requirements are missing (the
other test files are then not collected, see conftest.py)."""
import pytest

from conftest import MISSING, REQUIREMENTS


def test_requirements_are_installed():
    if MISSING:
        pytest.skip(f"not installed: {', '.join(MISSING)} (pip install -e python[test])")
    assert len(REQUIREMENTS) == 4
