"""Demonstrations in robomimic's HDF5 schema: writing ours, reading ours and robomimic's alike.

The schema (robomimic v0.1+, as in its released ``lift/ph/image.hdf5``)::

    data/                       attrs: total (int), env_args (JSON: env_name, type, env_kwargs)
      demo_<i>/                 attrs: num_samples (int T), model_file (MuJoCo XML)
        actions     (T, 7)      float64
        states      (T, S)      flattened MuJoCo state [time, qpos, qvel] before each action
        rewards     (T,)        dones (T,)
        obs/<key>   (T, ...)    the observation each action was taken from
        next_obs/<key> (T, ...) the observation after it
    mask/train, mask/valid      demo names (bytes)

Image observations are uint8 ``(T, H, W, 3)``, upright.

Why one module: the schema's writer and its reader, side by side, so that neither changes
without the other (the round-trip tests hold them together).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int

__all__ = [
    "DemoFileError",
    "Demos",
    "RobomimicWriter",
    "load_demos",
    "load_frames",
    "load_headings",
    "push_steps",
]


class DemoFileError(ValueError):
    """A demonstration file that cannot be used: its message names the file, demo and key."""


@dataclass(frozen=True)
class Demos:
    """Demonstrations as the model trains on them (demos have different lengths ``T_i``).

    Attributes:
        path: The file they came from.
        names: Demo group names, in file order (``demo_0``, ``demo_1``, ...), length ``N``.
        first_frames: Each demo's first image, uint8 with shape ``(N, H, W, 3)``.
        eef_pos: Each demo's end-effector positions, float64 arrays with shape ``(T_i, 3)``.
        gripper: Each demo's gripper actions (-1 open, +1 close), float64 ``(T_i,)``.
        env_args: The file's parsed ``data.attrs["env_args"]``.
    """

    path: str
    names: tuple[str, ...]
    first_frames: np.ndarray
    eef_pos: tuple[np.ndarray, ...]
    gripper: tuple[np.ndarray, ...]
    env_args: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    @property
    def lengths(self) -> np.ndarray:
        """Each demo's number of steps, int with shape ``(N,)``."""
        return np.array([len(p) for p in self.eef_pos], dtype=np.int64)


def _demo_sort_key(name: str) -> tuple[int, int | str]:
    # robomimic orders demo_10 after demo_9, not after demo_1.
    suffix = name.rpartition("_")[2]
    return (0, int(suffix)) if suffix.isdigit() else (1, name)


def load_demos(
    path: str | os.PathLike[str],
    image_key: str = "agentview_image",
    filter_key: str | None = None,
    *,
    eef_key: str = "robot0_eef_pos",
    image_size: int | None = 84,
    max_demos: int | None = None,
) -> Demos:
    """Reads first frames, end-effector paths and gripper actions from a robomimic file.

    Args:
        path: An HDF5 file in robomimic's schema (ours or robomimic's released ones).
        image_key: The ``obs/`` key of the image whose first frame is returned.
        filter_key: A ``mask/`` entry (``"train"``, ``"valid"``) selecting demos; ``None``
            reads all of ``data/``.
        eef_key: The ``obs/`` key of the end-effector positions.
        image_size: Expected frame side in pixels; ``None`` accepts any square size.
        max_demos: Read at most this many demos (in file order).

    Returns:
        :class:`Demos`.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DemoFileError: The file is not HDF5 or is truncated, lacks a group or key, holds a
            frame of the wrong size, an empty demo or a non-finite value; the message names
            file, demo and key.

    Example:
        A file with one demo of 5 steps and only the keys read here:

        >>> import tempfile, h5py, numpy as np
        >>> from stablenode_policy import load_demos
        >>> tmp = tempfile.NamedTemporaryFile(suffix=".hdf5")
        >>> with h5py.File(tmp.name, "w") as f:
        ...     f["data/demo_0/obs/agentview_image"] = np.zeros((5, 84, 84, 3), np.uint8)
        ...     f["data/demo_0/obs/robot0_eef_pos"] = np.zeros((5, 3))
        ...     f["data/demo_0/actions"] = np.zeros((5, 7))  # the last column: the gripper
        >>> demos = load_demos(tmp.name)
        >>> demos.names, demos.first_frames.shape, demos.eef_pos[0].shape, demos.gripper[0].shape
        (('demo_0',), (1, 84, 84, 3), (5, 3), (5,))
        >>> tmp.close()
    """
    import h5py

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(2, "no such demonstration file", path)
    if not h5py.is_hdf5(path):
        raise DemoFileError(f"{path}: not an HDF5 file")
    if max_demos is not None:
        check_int("max_demos", max_demos, 1, what="a positive int or None")

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DemoFileError(f"{path}: cannot be read as HDF5 (truncated or damaged): {e}") from None
    reading = [""]  # the demo being read, for the message of an error h5py raises
    try:
        with f:
            return _read(f, path, image_key, filter_key, eef_key, image_size, max_demos, reading)
    except DemoFileError:
        raise
    except (OSError, KeyError, TypeError, ValueError, RuntimeError, MemoryError) as e:
        # h5py's and numpy's own errors on a damaged file: one line, naming where
        where = f"{path}: data/{reading[0]}" if reading[0] else path
        detail = str(e).splitlines()[0] if str(e) else ""
        raise DemoFileError(f"{where}: cannot be read ({type(e).__name__}: {detail})") from None


def _read(
    f: Any,
    path: str,
    image_key: str,
    filter_key: str | None,
    eef_key: str,
    image_size: int | None,
    max_demos: int | None,
    reading: list[str],
) -> Demos:
    import h5py

    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise DemoFileError(f"{path}: no 'data' group; not a robomimic dataset")
    data = f["data"]
    if filter_key is None:
        names = sorted(data.keys(), key=_demo_sort_key)
    else:
        mask = f"mask/{filter_key}"
        if mask not in f:
            available = sorted(f["mask"].keys()) if isinstance(f.get("mask"), h5py.Group) else []
            raise DemoFileError(f"{path}: filter key {mask!r} is missing; available: {available}")
        entries = f[mask]
        if (
            not isinstance(entries, h5py.Dataset)
            or entries.ndim != 1
            or entries.dtype.kind not in "SUO"
        ):
            raise DemoFileError(f"{path}: {mask} is not a list of demo names")
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in entries[()]]
        missing = [n for n in names if n not in data]
        if missing:
            raise DemoFileError(f"{path}: {mask} names demos not in data/: {missing[:5]}")
        names = sorted(names, key=_demo_sort_key)
    if max_demos is not None:
        names = names[:max_demos]
    if not names:
        raise DemoFileError(f"{path}: no demos (filter_key={filter_key!r})")

    file_size = os.path.getsize(path)
    frames, eef_pos, gripper = [], [], []
    for name in names:
        reading[0] = name
        where = f"{path}: data/{name}"
        demo = data[name]
        if not isinstance(demo, h5py.Group):
            raise DemoFileError(f"{where} is not a group")
        image = _dataset(path, demo, name, f"obs/{image_key}")
        eef = _dataset(path, demo, name, f"obs/{eef_key}")
        actions = _dataset(path, demo, name, "actions")
        for key, array in (
            (f"obs/{eef_key}", eef),
            ("actions", actions),
            (f"obs/{image_key}", image),
        ):
            if array.ndim < 1:
                raise DemoFileError(f"{where}/{key} is a scalar; expected one entry per step")
        if image.shape[0] == 0 or eef.shape[0] == 0 or actions.shape[0] == 0:
            raise DemoFileError(f"{where} is empty (obs/{eef_key} has {eef.shape[0]} steps)")
        for key, array, kinds in (
            (f"obs/{eef_key}", eef, "fiu"),
            ("actions", actions, "fiu"),
            (f"obs/{image_key}", image, "u"),
        ):
            if array.dtype.kind not in kinds:
                raise DemoFileError(
                    f"{where}/{key} is {array.dtype} with shape {array.shape}; expected "
                    f"{'uint8 frames' if kinds == 'u' else 'numbers'}"
                )
        size = image.shape[1] if image_size is None or image.ndim < 2 else image_size
        if image.shape[1:] != (size, size, 3) or image.dtype != np.uint8:
            raise DemoFileError(
                f"{where}/obs/{image_key} has shape {image.shape} and dtype {image.dtype}; "
                f"expected (T, {size}, {size}, 3) uint8"
            )
        if eef.ndim != 2 or eef.shape[1] != 3:
            raise DemoFileError(f"{where}/obs/{eef_key} has shape {eef.shape}; expected (T, 3)")
        if actions.ndim != 2 or actions.shape[0] != eef.shape[0] or actions.shape[1] == 0:
            raise DemoFileError(
                f"{where}/actions has shape {actions.shape}; expected ({eef.shape[0]}, A) "
                f"to match obs/{eef_key}"
            )
        for key, array in ((f"obs/{eef_key}", eef), ("actions", actions)):
            # read whole below: a damaged header must not make us allocate what is not there
            if array.size * 8 > file_size:
                raise DemoFileError(
                    f"{where}/{key} declares {array.shape}, more than the file's "
                    f"{file_size} bytes hold"
                )
        eef = np.asarray(eef[()], dtype=np.float64)
        every_action = np.asarray(actions[()], dtype=np.float64)
        grip = every_action[:, -1].copy()
        for key, value in ((f"obs/{eef_key}", eef), ("actions", every_action)):
            if not np.isfinite(value).all():
                raise DemoFileError(f"{where}/{key} holds NaN or inf")
        if frames and image.shape[1:] != frames[0].shape:
            raise DemoFileError(
                f"{where}/obs/{image_key} frames are {image.shape[1:]}, "
                f"unlike {names[0]}'s {frames[0].shape}"
            )
        frames.append(np.asarray(image[0]))
        eef_pos.append(eef)
        gripper.append(grip)
    reading[0] = ""
    env_args = _parse_env_args(path, data.attrs.get("env_args"))
    return Demos(
        path=path,
        names=tuple(names),
        first_frames=np.stack(frames),
        eef_pos=tuple(eef_pos),
        gripper=tuple(gripper),
        env_args=env_args,
    )


def load_frames(
    path: str | os.PathLike[str],
    picks: Sequence[tuple[str, int]],
    image_key: str = "agentview_image",
) -> np.ndarray:
    """The frames at given steps of given demos, uint8 ``(len(picks), H, W, 3)``.

    Args:
        path: A robomimic HDF5 file (read by :func:`load_demos` first, which checks it).
        picks: ``(demo name, step)`` pairs.
        image_key: The ``obs/`` key of the images.

    Raises:
        DemoFileError: a demo or step the file does not hold.
    """
    import h5py

    path = os.fspath(path)
    out = []
    with h5py.File(path, "r") as f:
        for name, step in picks:
            key = f"data/{name}/obs/{image_key}"
            if key not in f:
                raise DemoFileError(f"{path}: no {key}")
            images = f[key]
            if not 0 <= step < images.shape[0]:
                raise DemoFileError(f"{path}: {key} has {images.shape[0]} frames, no step {step}")
            out.append(np.asarray(images[step], dtype=np.uint8))
    return np.stack(out)


def load_headings(
    path: str | os.PathLike[str], names: Sequence[str], quat_key: str = "robot0_eef_quat"
) -> list[np.ndarray]:
    """Each demo's hand heading (radians about the world's vertical) from its first step's,
    unwrapped, float64 ``(T_i,)``: what a model with the heading channel learns.

    Raises:
        DemoFileError: a demo without ``obs/<quat_key>`` of shape ``(T, 4)``, or a
            non-finite quaternion.
    """
    import h5py

    from stablenode_policy.lift.rotations import yaw_of

    path = os.fspath(path)
    out = []
    with h5py.File(path, "r") as f:
        for name in names:
            key = f"data/{name}/obs/{quat_key}"
            if key not in f:
                raise DemoFileError(f"{path}: no {key}")
            quat = np.asarray(f[key][()], dtype=np.float64)
            if quat.ndim != 2 or quat.shape[1] != 4 or not np.isfinite(quat).all():
                raise DemoFileError(f"{path}: {key} must be finite (T, 4), got {quat.shape}")
            heading = np.unwrap([yaw_of(q) for q in quat])
            out.append(heading - heading[0])
    return out


def push_steps(path: str | os.PathLike[str], names: Sequence[str]) -> list[int]:
    """Each demo's push step (``stablenode collect --push``: ``attrs["stablenode_push"]``),
    0 for a demo that was not pushed."""
    import h5py

    steps = []
    with h5py.File(os.fspath(path), "r") as f:
        for name in names:
            raw = f[f"data/{name}"].attrs.get("stablenode_push")
            try:
                steps.append(0 if raw is None else int(json.loads(raw)[0]))
            except (ValueError, TypeError, IndexError) as e:
                raise DemoFileError(
                    f"{os.fspath(path)}: data/{name} attrs['stablenode_push'] is {raw!r}, not "
                    f"[step, dx, dy] ({e})"
                ) from None
    return steps


def _dataset(path: str, demo: Any, name: str, key: str) -> Any:
    import h5py

    if key not in demo or not isinstance(demo[key], h5py.Dataset):
        raise DemoFileError(f"{path}: data/{name}/{key} is missing")
    return demo[key]


def _parse_env_args(path: str, raw: Any) -> dict[str, Any]:
    if raw is None:
        return {}
    try:
        env_args = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (TypeError, ValueError) as e:
        raise DemoFileError(f"{path}: data.attrs['env_args'] is not JSON ({e})") from None
    if not isinstance(env_args, dict):
        raise DemoFileError(
            f"{path}: data.attrs['env_args'] is not a JSON object (got {type(env_args).__name__})"
        )
    return env_args


def differing_keys(held: Mapping[str, Any], wanted: Mapping[str, Any]) -> list[str]:
    """The keys whose values differ between two ``env_args`` (either missing one counts)."""
    return sorted(k for k in held.keys() | wanted.keys() if held.get(k) != wanted.get(k))


class RobomimicWriter:
    """Writes demos in robomimic's schema, atomically.

    Everything goes to a temporary file beside ``path``, renamed onto ``path`` by
    :meth:`close` once the masks and totals are in; leaving the ``with`` block by an
    exception (``KeyboardInterrupt`` included) deletes it, so ``path`` only ever holds a whole
    file (or whatever it held before).

    With ``resume``, the temporary file is ``.<name>.partial`` beside ``path`` and outlives an
    interrupted writer: each demo is flushed to disk as it is added, and a writer made later
    with ``resume`` and the same ``env_args`` opens it again and goes on after its last whole
    demo (:attr:`names` lists the demos it holds). A demo cut off half-written is dropped.

    Args:
        path: Destination ``.hdf5``.
        env_args: robomimic's environment metadata: ``env_name``, ``type`` (1 = robosuite),
            ``env_kwargs``; stored as JSON.
        image_keys: Observation keys that are images, stored gzip-compressed, chunked by frame.
        resume: Keep an interrupted file and continue it (above).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        env_args: Mapping[str, Any],
        image_keys: Sequence[str] = ("agentview_image",),
        resume: bool = False,
    ) -> None:
        import h5py

        for key in ("env_name", "type", "env_kwargs"):
            if key not in env_args:
                raise ValueError(f"env_args must have {key!r}, got keys {sorted(env_args)}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._env_args = json.dumps(dict(env_args))
        self._image_keys = set(image_keys)
        self.names: list[str] = []
        self.total = 0
        self.resume = resume
        if resume:
            self._tmp = self.path.parent / f".{self.path.name}.partial"
            if self._tmp.exists():
                self._reopen()
                return
            self._file = h5py.File(self._tmp, "w")
        else:
            fd, tmp = tempfile.mkstemp(
                dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".partial"
            )
            os.close(fd)
            # mkstemp makes the file private (0600); give the dataset the usual umask
            # permissions.
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
            self._tmp = Path(tmp)
            self._file = h5py.File(self._tmp, "w")
        self._data = self._file.create_group("data")
        if resume:  # what the demos were collected with, for the writer that goes on
            self._data.attrs["env_args"] = self._env_args
            self._file.flush()

    def _reopen(self) -> None:
        """Opens an interrupted file again (``resume``), after its last whole demo."""
        import h5py

        try:
            self._file = h5py.File(self._tmp, "r+")
        except OSError as e:
            raise ValueError(
                f"{self._tmp} (an interrupted collection) cannot be opened ({e}); another "
                f"collection may be writing it, or it was cut off mid-write: remove it to "
                f"start over"
            ) from None
        self._data = self._file.require_group("data")
        held = json.loads(self._data.attrs.get("env_args", "{}"))
        wanted = json.loads(self._env_args)
        if held != wanted:
            self._file.close()
            differ = differing_keys(held, wanted)
            raise ValueError(
                f"{self._tmp} holds demos collected with other settings ({', '.join(differ)} "
                f"differ); remove it, or collect without --resume"
            )
        for name in sorted(self._data, key=_demo_sort_key):
            if "num_samples" not in self._data[name].attrs:  # cut off while it was written
                del self._data[name]
                continue
            self.names.append(name)
            self.total += int(self._data[name].attrs["num_samples"])
        if self.names != [f"demo_{i}" for i in range(len(self.names))]:
            self._file.close()
            raise ValueError(f"{self._tmp}: its demos {self.names} are not demo_0, demo_1, ...")

    @property
    def partial(self) -> Path:
        """The file being written, renamed onto ``path`` by :meth:`close`."""
        return self._tmp

    def demo_attrs(self, name: str) -> dict[str, Any]:
        """The attributes of demo ``name`` as written (a resumed file's demos included)."""
        return dict(self._data[name].attrs)

    def add_demo(
        self,
        *,
        actions: np.ndarray,
        states: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        obs: Mapping[str, np.ndarray],
        next_obs: Mapping[str, np.ndarray],
        model_file: str,
        attrs: Mapping[str, Any] | None = None,
    ) -> str:
        """Appends one demo of ``T`` steps; every array's first axis is ``T``. ``attrs`` go
        into the demo group's attributes beside robomimic's ``num_samples`` and ``model_file``.

        Returns:
            Its group name, ``demo_<i>``.
        """
        actions = np.asarray(actions, dtype=np.float64)
        T = len(actions)
        if T == 0 or actions.ndim != 2:
            raise ValueError(f"actions must have shape (T, A), T >= 1, got {actions.shape}")
        arrays = {"actions": actions, "states": states, "rewards": rewards, "dones": dones}
        arrays |= {f"obs/{k}": v for k, v in obs.items()}
        arrays |= {f"next_obs/{k}": v for k, v in next_obs.items()}
        if set(obs) != set(next_obs):
            raise ValueError(f"obs keys {sorted(obs)} differ from next_obs keys {sorted(next_obs)}")
        name = f"demo_{len(self.names)}"
        group = self._data.create_group(name)
        for key, value in arrays.items():
            value = np.asarray(value)
            if len(value) != T:
                raise ValueError(f"{key} has {len(value)} steps, expected T = {T} like actions")
            if key.split("/")[-1] in self._image_keys:
                group.create_dataset(
                    key,
                    data=value,
                    chunks=(1, *value.shape[1:]),
                    compression="gzip",
                    compression_opts=4,
                )
            else:
                group.create_dataset(key, data=value)
        group.attrs["model_file"] = model_file
        group.attrs.update(dict(attrs or {}))
        group.attrs["num_samples"] = T  # last: a resumed file keeps the demos that have it
        if self.resume:
            self._file.flush()
        self.names.append(name)
        self.total += T
        return name

    def close(self, valid_fraction: float = 0.1, seed: int = 0) -> Path:
        """Writes the masks and totals and moves the file into place.

        Args:
            valid_fraction: Share of demos in ``mask/valid`` (robomimic's default split is
                0.1); the rest are in ``mask/train``.
            seed: Seeds the split.

        Returns:
            The destination path.
        """
        if not 0 <= valid_fraction < 1:
            raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction!r}")
        if not self.names:
            raise ValueError(f"no demos were added; {self.path} not written")
        order = np.random.default_rng(seed).permutation(len(self.names))
        n_valid = int(round(valid_fraction * len(self.names)))
        valid = sorted((self.names[i] for i in order[:n_valid]), key=_demo_sort_key)
        train = sorted((self.names[i] for i in order[n_valid:]), key=_demo_sort_key)
        mask = self._file.create_group("mask")
        mask.create_dataset("train", data=np.array(train, dtype="S"))
        mask.create_dataset("valid", data=np.array(valid, dtype="S"))
        self._data.attrs["total"] = self.total
        self._data.attrs["env_args"] = self._env_args
        self._file.close()
        with open(self._tmp, "rb") as f:  # on disk (a full disk says so here) before the rename
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Drops everything written; ``path`` is left untouched."""
        if self._file.id.valid:
            self._file.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> RobomimicWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.resume and self._tmp.exists():
            # Kept for a later writer with resume; closed, so all it holds is on disk.
            if self._file.id.valid:
                self._file.close()
        elif exc_type is not None or self._tmp.exists():
            # An exception, or a with-block that never called close(): no half file stays.
            self.abort()
