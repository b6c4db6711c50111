"""The examples in the science modules' docstrings run and give what they show (scikit-image's
habit: an example that has rotted is a wrong document)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import services

MODULES = sorted(m.name for m in pkgutil.walk_packages(services.__path__, "services.")
                 if not m.name.startswith("services.db.migrations"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             report=False, verbose=False)
    assert result.failed == 0, f"{name}: {result.failed} of {result.attempted} docstring examples failed"
