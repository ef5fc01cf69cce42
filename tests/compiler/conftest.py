"""Marks every test collected under tests/compiler/ with ``compiler`` (see this package's docstring)."""

import pathlib

import pytest

_HERE = pathlib.Path(__file__).resolve().parent


def pytest_collection_modifyitems(config, items):
    # A conftest's hooks see the whole session's items, so only those collected in this folder are marked.
    for item in items:
        if _HERE in item.path.resolve().parents:
            item.add_marker(pytest.mark.compiler)
