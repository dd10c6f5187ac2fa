"""Fuzzed demonstration files: a valid robomimic file, mutated by hypothesis, either loads
correctly or is refused with one :class:`DemoFileError` that names the file (and the demo, where
one is at fault); never another exception, a hang, or an allocation beyond the file's size.

The mutations: groups and datasets removed, datasets replaced by ones of another dtype or shape,
empty demos, NaN and inf in actions and positions, the file truncated, ``env_args`` and mask
entries that are not what they claim, demo names that do not sort, and datasets that declare
sizes far beyond the file (chunked, never written, so the file stays small)."""

from __future__ import annotations

import shutil
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_datasets_robomimic import write_tiny

from stablenode_policy.datasets import DemoFileError, Demos, load_demos

#: Examples per fuzz test (the closing note reports the total the suite tries).
EXAMPLES = 1000
DEMOS = ("demo_0", "demo_1", "demo_2")
KEYS = ("actions", "obs/agentview_image", "obs/robot0_eef_pos", "states", "obs", "next_obs")


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    return write_tiny(tmp_path_factory.mktemp("fuzz") / "valid.hdf5", steps=(3, 2, 4))


def _ok_name(name: str) -> bool:
    return "/" not in name and "." != name and "\x00" not in name and name.strip() == name


demo = st.sampled_from(DEMOS)
dataset = st.tuples(demo, st.sampled_from(KEYS[:4])).map(lambda t: f"data/{t[0]}/{t[1]}")
anything = st.one_of(
    st.sampled_from(["data", "mask", "mask/train", "mask/valid"]),
    demo.map(lambda d: f"data/{d}"),
    st.tuples(demo, st.sampled_from(KEYS)).map(lambda t: f"data/{t[0]}/{t[1]}"),
)
BAD_ARRAYS = st.sampled_from(
    [
        np.array([b"abc", b"de"]),  # strings
        np.zeros((3,)),  # one axis too few
        np.zeros((3, 2, 2, 2)),  # too many
        np.zeros((0, 3)),  # empty
        np.zeros((3, 7), dtype=np.complex64),
        np.zeros((3, 84, 84, 3), dtype=np.float32),  # a float image
        np.zeros((5, 40, 40, 3), dtype=np.uint8),  # a small image
        np.zeros((2, 7), dtype=bool),
        np.array(7.0),  # a scalar
    ]
)
MUTATIONS = st.one_of(
    st.tuples(st.just("delete"), anything),
    st.tuples(st.just("replace"), dataset, BAD_ARRAYS),
    st.tuples(
        st.just("nonfinite"),
        st.tuples(demo, st.sampled_from(["actions", "obs/robot0_eef_pos"])).map(
            lambda t: f"data/{t[0]}/{t[1]}"
        ),
        st.sampled_from([np.nan, np.inf, -np.inf, 1e308 * 10]),
        st.integers(0, 40),
    ),
    st.tuples(st.just("truncate"), st.floats(0.0, 0.999)),
    st.tuples(
        st.just("env_args"),
        st.sampled_from(['{"env_name": ', "[1, 2]", "null", "1", "\udcff", '"Lift"']),
    ),
    st.tuples(st.just("rename"), demo, st.text(min_size=1, max_size=12).filter(_ok_name)),
    st.tuples(
        st.just("mask"),
        st.sampled_from(["train", "valid"]),
        st.sampled_from(
            [np.array([1, 2]), np.array([[b"demo_0"]]), np.array(b"demo_0"), np.array([], "S1")]
        ),
    ),
    st.tuples(
        st.just("huge"),
        dataset,
        st.sampled_from([10**6, 10**9, 10**12]),
    ),
)


def mutate(path: Path, mutation: tuple) -> None:
    kind, *args = mutation
    if kind == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * args[0])])
        return
    with h5py.File(path, "r+") as f:
        if kind == "delete":
            if args[0] in f:
                del f[args[0]]
        elif kind == "replace" and args[0] in f:
            del f[args[0]]
            f[args[0]] = args[1]
        elif kind == "nonfinite" and args[0] in f and _numeric(f[args[0]]):
            values = f[args[0]][()].astype(np.float64)
            if values.size:
                values.flat[args[2] % values.size] = args[1]
            del f[args[0]]
            f[args[0]] = values
        elif kind == "env_args" and "data" in f:
            try:
                f["data"].attrs["env_args"] = args[0]
            except UnicodeEncodeError:
                f["data"].attrs["env_args"] = np.void(b"\xff\xfe")
        elif kind == "rename" and f"data/{args[0]}" in f and f"data/{args[1]}" not in f:
            f.move(f"data/{args[0]}", f"data/{args[1]}")
        elif kind == "mask" and f"mask/{args[0]}" in f:
            del f[f"mask/{args[0]}"]
            f[f"mask/{args[0]}"] = args[1]
        elif kind == "huge" and args[0] in f:
            old = f[args[0]]
            shape = (args[1], *old.shape[1:])
            chunks = (1, *old.shape[1:])
            del f[args[0]]
            f.create_dataset(args[0], shape=shape, dtype=old.dtype, chunks=chunks)


def _numeric(array: h5py.Dataset) -> bool:
    return array.dtype.kind in "fiu" and array.size <= 10**4


def check_loaded(demos: Demos) -> None:
    assert len(demos.names) == len(demos.first_frames) == len(demos.eef_pos) > 0
    for eef, grip in zip(demos.eef_pos, demos.gripper, strict=True):
        assert eef.ndim == 2 and eef.shape[1] == 3 and len(eef) == len(grip) > 0
        assert np.isfinite(eef).all() and np.isfinite(grip).all()
    assert isinstance(demos.env_args, dict)


@settings(
    max_examples=EXAMPLES,
    deadline=30_000,  # a hang, not a slow case: the machine may be busy
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(
    mutations=st.lists(MUTATIONS, min_size=1, max_size=3),
    filter_key=st.sampled_from([None, "train", "valid"]),
)
def test_a_mutated_file_loads_or_is_refused_with_one_clear_error(
    valid, tmp_path_factory, mutations, filter_key
):
    path = tmp_path_factory.getbasetemp() / "fuzz_case" / "mutated.hdf5"  # one file, rewritten
    path.parent.mkdir(exist_ok=True)
    shutil.copy(valid, path)
    for mutation in mutations:
        event(f"mutation: {mutation[0]}")
        try:
            mutate(path, mutation)
        except OSError:  # an earlier truncation: h5py cannot open it to mutate further
            break
    size = path.stat().st_size
    tracemalloc.start()
    try:
        demos = load_demos(path, filter_key=filter_key)
    except DemoFileError as e:
        message = str(e)
        assert str(path) in message and "\n" not in message, message
        event("refused" + (" (a demo named)" if ": data/" in message else ""))
    else:
        check_loaded(demos)
        event("loaded")
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak <= size + (1 << 20), f"{peak} bytes allocated for a {size}-byte file"


def test_a_refusal_names_the_demo_at_fault(valid, tmp_path):
    for mutation, demo_name in (
        (("replace", "data/demo_1/obs/robot0_eef_pos", np.array([b"abc", b"de"])), "demo_1"),
        (("huge", "data/demo_2/actions", 10**12), "demo_2"),
        (("nonfinite", "data/demo_0/actions", np.inf, 4), "demo_0"),
        (("replace", "data/demo_2/actions", np.zeros((4, 7), dtype=np.complex64)), "demo_2"),
    ):
        path = tmp_path / f"{mutation[0]}.hdf5"
        shutil.copy(valid, path)
        mutate(path, mutation)
        with pytest.raises(DemoFileError, match=f"data/{demo_name}"):
            load_demos(path)


def test_broken_env_args_are_refused(valid, tmp_path):
    for raw, message in (('{"env_name": ', "not JSON"), ("[1, 2]", "not a JSON object")):
        path = tmp_path / "env_args.hdf5"
        shutil.copy(valid, path)
        mutate(path, ("env_args", raw))
        with pytest.raises(DemoFileError, match=message):
            load_demos(path)
