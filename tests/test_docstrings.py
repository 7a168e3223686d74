"""The runnable ``Example:`` sections of the public modules' docstrings run and print what they say."""

import doctest
import importlib

import pytest
import torch

MODULES = ["fopasm", "fopasm.functional", "fopasm.marker", "fopasm.subspace", "fopasm.block", "fopasm.lightfield",
           "fopasm.wrap", "fopasm.discovery", "fopasm.fusion", "fopasm.adapters"]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that save a file write it here
    module = importlib.import_module(name)
    result = doctest.testmod(module, extraglobs={"torch": torch}, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0, f"{result.failed} of {result.attempted} docstring examples failed in {name}"
