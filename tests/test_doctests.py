"""The examples in the public API's docstrings run, as doctest runs them."""

from __future__ import annotations

import doctest
import importlib
import inspect

import pytest

import stablenode_policy

#: Public names without a docstring example yet; the rest of the API must have one that runs.
NO_EXAMPLE_YET = {
    "DynamicsTerms", "Lyapunov", "RegionLyapunov", "initial_point_loss",
    "mlp_conditioner", "mse_trajectory_loss", "trajectory_loss", "LIFT_RECIPES", "LiftConfig",
    "LiftEnv", "LiftModelConfig", "RobomimicAgent", "RobomimicPolicy", "StableNODEPolicy",
    "TrackerConfig", "load_demos",
}  # fmt: skip
WITH_EXAMPLES = [n for n in stablenode_policy.__all__ if n not in NO_EXAMPLE_YET]


@pytest.mark.parametrize("name", WITH_EXAMPLES)
def test_the_docstring_example_runs(name):
    obj = getattr(stablenode_policy, name)
    module = importlib.import_module(obj.__module__)
    finder = doctest.DocTestFinder(recurse=False)
    (test,) = finder.find(obj, name, module=module, globs={})
    assert test.examples, f"{name}'s docstring has no example"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    runner.run(test)
    assert runner.failures == 0, f"{name}: {runner.failures} of {runner.tries} examples failed"


def test_the_list_of_names_without_examples_is_not_stale():
    for name in sorted(NO_EXAMPLE_YET):
        obj = getattr(stablenode_policy, name)
        assert ">>>" not in (inspect.getdoc(obj) or ""), f"{name} has an example: test it"
