"""Fuzzed checkpoints: a shipped Lift checkpoint, mutated by hypothesis (tensors, shapes, dtypes,
entries removed or added, config and normalization values out of range, the header, the bytes),
either loads into a policy that plans finite waypoints or is refused with one
:class:`CheckpointError` naming the file; a pickle with a foreign payload never runs it."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from stablenode_policy.checkpoint import CheckpointError, load_checkpoint
from stablenode_policy.lift.policy import StableNODEPolicy

#: Examples per run (the closing note reports the total the suite tries).
EXAMPLES = 150
SHIPPED = str(Path(__file__).resolve().parents[1] / "checkpoints" / "lift120.pt")


@pytest.fixture(scope="module")
def shipped() -> dict:
    return load_checkpoint(SHIPPED, kind="lift")


BAD_VALUES = st.sampled_from(
    [-1, 0, 10**9, 10**15, 1e308, math.nan, math.inf, -math.inf, "abc", None, [], [-1], [0.5],
     {"a": 1}, True, [10**9, 10**9], "", [1, 2, 3]]
)  # fmt: skip
TENSORS = st.sampled_from(
    [torch.zeros(0), torch.zeros(3), torch.zeros(7, 7, 7), torch.full((2,), math.nan),
     torch.zeros(2, dtype=torch.int64), "not a tensor", [1.0, 2.0], torch.zeros(10**6)]
)  # fmt: skip
MUTATIONS = st.one_of(
    st.tuples(st.just("tensor"), st.integers(0, 10**6), TENSORS),
    st.tuples(st.just("drop weight"), st.integers(0, 10**6)),
    st.tuples(st.just("add weight"), TENSORS),
    st.tuples(st.just("scale"), st.integers(0, 10**6), st.sampled_from([math.nan, 1e39, 0.0])),
    st.tuples(
        st.just("config"),
        st.sampled_from(["model_config", "normalization"]),
        st.integers(0, 100),
        BAD_VALUES,
    ),  # fmt: skip
    st.tuples(
        st.just("drop field"),
        st.sampled_from(["model_config", "normalization"]),
        st.integers(0, 100),
    ),  # fmt: skip
    st.tuples(st.just("unknown field"), st.sampled_from(["model_config", "normalization"])),
    st.tuples(
        st.just("entry"),
        st.sampled_from(
            ["model_config", "normalization", "state_dict", "format", "version", "kind"]
        ),
        BAD_VALUES,
    ),  # fmt: skip
)


def mutate(checkpoint: dict, mutation: tuple) -> None:
    kind, *args = mutation
    state = checkpoint["state_dict"]
    if kind in ("tensor", "drop weight", "add weight", "scale"):
        if not isinstance(state, dict) or not state:
            return  # an earlier mutation replaced or emptied the state_dict itself
        names = sorted(state)
    if kind == "tensor":
        state[names[args[0] % len(names)]] = args[1]
    elif kind == "drop weight":
        del state[names[args[0] % len(names)]]
    elif kind == "add weight":
        state["extra.weight"] = args[0]
    elif kind == "scale":
        name = names[args[0] % len(names)]
        if isinstance(state[name], torch.Tensor) and state[name].is_floating_point():
            state[name] = state[name] * args[1]
    elif kind in ("config", "drop field", "unknown field"):
        entry = checkpoint[args[0]]
        if not isinstance(entry, dict):
            return
        fields = sorted(entry)
        if kind == "config":
            entry[fields[args[1] % len(fields)]] = args[2]
        elif kind == "drop field":
            del entry[fields[args[1] % len(fields)]]
        else:
            entry["no_such_field"] = 1
    elif kind == "entry":
        checkpoint[args[0]] = args[1]


def plans_finite_or_says_why(policy: StableNODEPolicy) -> bool:
    """A plan of random frames is finite, or refused with a FloatingPointError (never NaN)."""
    frames = np.random.default_rng(0).integers(0, 255, (4, 84, 84, 3), dtype=np.uint8)
    try:
        return bool(np.isfinite(policy.plan(frames, full=True)).all())
    except FloatingPointError as e:
        return "NaN or inf" in str(e)


@settings(
    max_examples=EXAMPLES,
    deadline=30_000,  # a hang, not a slow case: the machine may be busy
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(mutations=st.lists(MUTATIONS, min_size=1, max_size=3))
def test_a_mutated_checkpoint_loads_or_is_refused_with_one_clear_error(
    shipped, tmp_path_factory, mutations
):
    import copy

    checkpoint = copy.deepcopy(shipped)
    for mutation in mutations:
        event(f"mutation: {mutation[0]}")
        mutate(checkpoint, mutation)
    path = tmp_path_factory.getbasetemp() / "fuzz_case" / "model.pt"  # one file, rewritten
    path.parent.mkdir(exist_ok=True)
    torch.save(checkpoint, path)
    try:
        policy = StableNODEPolicy.load(path)
    except CheckpointError as e:
        message = str(e)
        assert str(path) in message and "\n" not in message, message
        event("refused")
    else:
        assert plans_finite_or_says_why(policy), mutations
        event("loaded")


def test_truncated_checkpoints_are_refused(tmp_path):
    data = open(SHIPPED, "rb").read()
    for fraction in (0.0, 0.1, 0.5, 0.99):
        path = tmp_path / f"cut{fraction}.pt"
        path.write_bytes(data[: int(len(data) * fraction)])
        with pytest.raises(CheckpointError, match="not a readable checkpoint"):
            StableNODEPolicy.load(path)


class _Payload:
    """Unpickling this would create a file: what a foreign payload could do."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mknod, (self.marker,))


def test_a_foreign_pickle_payload_is_refused_and_never_runs(shipped, tmp_path):
    marker = tmp_path / "ran"
    for where in ("top", "state_dict", "model_config"):
        checkpoint = dict(shipped)
        if where == "top":
            checkpoint["payload"] = _Payload(str(marker))
        elif where == "state_dict":
            checkpoint["state_dict"] = {**shipped["state_dict"], "x": _Payload(str(marker))}
        else:
            checkpoint["model_config"] = {**shipped["model_config"], "x": _Payload(str(marker))}
        path = tmp_path / f"{where}.pt"
        torch.save(checkpoint, path)
        with pytest.raises(CheckpointError, match="not a readable checkpoint"):
            StableNODEPolicy.load(path)
        assert not marker.exists()
