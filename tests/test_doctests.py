"""The examples in the public API's docstrings run, as doctest runs them."""

from __future__ import annotations

import doctest
import inspect
import sys
from collections.abc import Mapping

import pytest

import stablenode_policy

#: Public names whose example builds the robosuite simulator: ``-m "not sim"`` skips them.
NEEDS_SIM = {"LiftEnv", "TaskEnv"}
NAMES = [
    pytest.param(n, marks=pytest.mark.sim) if n in NEEDS_SIM else n
    for n in stablenode_policy.__all__
]


def _documented(name: str, obj: object) -> tuple[object, str]:
    """What holds ``name``'s example, and the module it is in: a class or function itself;
    for a constant (an instance has no docstring of its own at run time), the class of its
    entries, defined in the module that defines the constant."""
    if inspect.isclass(obj) or inspect.isroutine(obj):
        return obj, obj.__module__
    entries = obj.values() if isinstance(obj, Mapping) else [obj]
    kinds = {type(v) for v in entries}
    assert len(kinds) == 1, f"{name}: its entries are of several classes {kinds}"
    (kind,) = kinds
    module = sys.modules[kind.__module__]
    assert getattr(module, name, None) is obj, f"{name} is not defined beside {kind.__name__}"
    return kind, kind.__module__


@pytest.mark.parametrize("name", NAMES)
def test_the_docstring_example_runs(name):
    obj = getattr(stablenode_policy, name)
    holder, module = _documented(name, obj)
    finder = doctest.DocTestFinder(recurse=False)
    (test,) = finder.find(holder, name, module=sys.modules[module], globs={})
    assert test.examples, f"{name}'s docstring has no example"
    assert any(name in example.source for example in test.examples), f"{name}'s example: unused"
    simulator_before = "robosuite" in sys.modules
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    runner.run(test)
    assert runner.failures == 0, f"{name}: {runner.failures} of {runner.tries} examples failed"
    if name not in NEEDS_SIM and not simulator_before:
        assert "robosuite" not in sys.modules, f"{name}'s example imports robosuite: mark it sim"


def test_the_names_said_to_need_the_simulator_are_public():
    assert set(NEEDS_SIM) <= set(stablenode_policy.__all__)
