"""robomimic's BC-RNN ("LSTM-GMM"), trained by robomimic's own code on a robomimic HDF5 file.

The peer of the Lift results: the agent is built by ``robomimic.config.config_factory("bc")``
and ``robomimic.algo.algo_factory`` with the settings of robomimic's paper configs
(``robomimic/scripts/generate_paper_configs.py``, :data:`SETTINGS`), its data served by
robomimic's ``SequenceDataset``, its gradient steps taken by robomimic's
``TrainUtils.run_epoch`` and its checkpoints written by ``TrainUtils.save_model``, so that
robomimic's ``FileUtils.policy_from_checkpoint`` loads them. What is ours is only the loop
around it, which makes a run fit a 2-core machine and survive being stopped:

- the run is measured in **training CPU-seconds** (this process's CPU time inside
  ``run_epoch``, all threads), not in robomimic's 600 epochs, which would take days here;
  ``cpu_hours`` (or ``steps``) says where it ends;
- a checkpoint ``models/model_step_NNNNNNN.pth`` (robomimic's format) with a sidecar
  ``.json`` (step, CPU-seconds, the file's size and SHA-256) is written every ``save_minutes``
  of training and at the end, and ``resume.pt`` (weights, optimizer and scheduler states,
  counters) beside it, so ``resume=True`` loses at most ``save_minutes`` of a stopped run;
- ``log.jsonl`` holds one line per ``log_steps`` gradient steps (loss, CPU-seconds), the small
  record behind the success-against-training-time figure.

Two kinds (:data:`SETTINGS`): ``image`` (robomimic's standard image observations,
``agentview_image`` and ``robot0_eye_in_hand_image`` with the proprio keys; collect them with
``stablenode collect --wrist-camera``) and ``low_dim`` (the privileged row: proprio and the
cube's state ``object``). The image backbone is robomimic's ``ResNet18Conv`` where torchvision
loads and ``ShallowConv`` where it does not (:mod:`.torchvision_standin`); the run's
``meta.json`` names it.

Example::

    stablenode baseline bc-rnn --dataset runs/datasets/lift_scripted.hdf5 \\
        --kind image --cpu-hours 3 --out runs/bc_rnn_image --resume

Why one module: the whole peer (robomimic's config, data, loop and checkpoint format) in one
place, to be read beside robomimic's own ``train.py``; it is the only code that drives
robomimic's training.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import time
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.records import (
    append_jsonl,
    file_sha256,
    open_jsonl,
    read_jsonl,
    write_json,
)

__all__ = [
    "KINDS",
    "SETTINGS",
    "bc_rnn_config",
    "copy_small_records",
    "robomimic_modules",
    "train_bc_rnn",
]

#: The two BC-RNN rows: robomimic's paper-config settings for image and low-dim datasets.
#: ``epoch_steps``: gradient steps in one of robomimic's epochs (its learning-rate schedule and
#: the ``epoch`` it passes to the algorithm count these).
SETTINGS: dict[str, dict[str, Any]] = {
    "image": {
        "rnn_hidden_dim": 1000,
        "batch_size": 16,
        "epoch_steps": 500,
        "low_dim": ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"],
        "rgb": ["agentview_image", "robot0_eye_in_hand_image"],
        "hdf5_cache_mode": "low_dim",
    },
    "low_dim": {
        "rnn_hidden_dim": 400,
        "batch_size": 100,
        "epoch_steps": 100,
        "low_dim": ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"],
        "rgb": [],
        "hdf5_cache_mode": "all",
    },
}
KINDS = tuple(SETTINGS)
#: Both kinds (robomimic's ``modify_bc_rnn_config_for_dataset``).
SEQ_LENGTH = 10
LEARNING_RATE = 1e-4


def robomimic_modules() -> dict[str, Any]:
    """robomimic's modules this path uses, imported behind the torchvision stand-in.

    Returns:
        ``{"config_factory", "algo_factory", "ObsUtils", "FileUtils", "TrainUtils",
        "TorchUtils", "LogUtils", "torchvision": bool}`` (whether the real torchvision loaded).
    """
    from .torchvision_standin import install

    real = install()
    try:
        import robomimic.utils.file_utils as FileUtils
        import robomimic.utils.log_utils as LogUtils
        import robomimic.utils.obs_utils as ObsUtils
        import robomimic.utils.torch_utils as TorchUtils
        import robomimic.utils.train_utils as TrainUtils
        from robomimic.algo import algo_factory
        from robomimic.config import config_factory
    except ImportError as e:
        raise ImportError(
            f"the BC-RNN baseline needs robomimic 0.3.0 ({e}); install it with "
            "`pip install --no-deps robomimic==0.3.0` (its torchvision pin does not load beside "
            "the CPU torch) and `pip install psutil termcolor tensorboardX`"
        ) from e
    return {
        "config_factory": config_factory,
        "algo_factory": algo_factory,
        "ObsUtils": ObsUtils,
        "FileUtils": FileUtils,
        "TrainUtils": TrainUtils,
        "TorchUtils": TorchUtils,
        "LogUtils": LogUtils,
        "torchvision": real,
    }


def bc_rnn_config(
    dataset: str | os.PathLike[str],
    kind: str = "image",
    *,
    out: str | os.PathLike[str] = "runs/bc_rnn",
    backbone: str | None = None,
    filter_key: str | None = None,
    seed: int = 1,
) -> Any:
    """robomimic's BC-RNN config for ``dataset``, as its paper configs set it.

    Args:
        dataset: The robomimic HDF5 file.
        kind: ``"image"`` or ``"low_dim"`` (:data:`SETTINGS`).
        out: ``train.output_dir``.
        backbone: The image backbone: ``"ResNet18Conv"`` (robomimic's own; needs torchvision)
            or ``"ShallowConv"``; ``None``: ResNet18Conv where torchvision loads, else
            ShallowConv.
        filter_key: ``mask/<filter_key>`` demos only; ``None``: every demo.
        seed: ``train.seed`` (robomimic's default is 1).

    Returns:
        A locked ``robomimic.config.BCConfig``.
    """
    if kind not in SETTINGS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    rm = robomimic_modules()
    if backbone is None:
        backbone = "ResNet18Conv" if rm["torchvision"] else "ShallowConv"
    if backbone not in ("ResNet18Conv", "ShallowConv"):
        raise ValueError(f"backbone must be ResNet18Conv or ShallowConv, got {backbone!r}")
    if backbone == "ResNet18Conv" and not rm["torchvision"]:
        raise ValueError("backbone ResNet18Conv needs torchvision, which does not load here")
    s = SETTINGS[kind]
    config = rm["config_factory"]("bc")
    with config.unlocked():
        config.experiment.name = f"bc_rnn_{kind}"
        config.experiment.validate = False
        config.experiment.rollout.enabled = False  # evaluated by `stablenode evaluate`
        config.experiment.save.enabled = False  # saved by train_bc_rnn's own clock
        config.experiment.logging.log_tb = False
        config.experiment.epoch_every_n_steps = s["epoch_steps"]
        config.train.data = str(dataset)
        config.train.output_dir = str(out)
        config.train.seed = seed
        config.train.cuda = False
        config.train.num_data_workers = 0  # one core for training; the other runs the rest
        config.train.hdf5_cache_mode = s["hdf5_cache_mode"]
        config.train.hdf5_filter_key = filter_key
        config.train.batch_size = s["batch_size"]
        config.train.seq_length = SEQ_LENGTH
        config.algo.optim_params.policy.learning_rate.initial = LEARNING_RATE
        config.algo.actor_layer_dims = ()
        config.algo.gmm.enabled = True
        config.algo.rnn.enabled = True
        config.algo.rnn.horizon = SEQ_LENGTH
        config.algo.rnn.hidden_dim = s["rnn_hidden_dim"]
        obs = config.observation
        obs.modalities.obs.low_dim = list(s["low_dim"])
        obs.modalities.obs.rgb = list(s["rgb"])
        obs.modalities.goal.low_dim = []
        obs.modalities.goal.rgb = []
        rgb = obs.encoder.rgb
        rgb.core_class = "VisualCore"
        rgb.core_kwargs.feature_dimension = 64
        rgb.core_kwargs.backbone_class = backbone
        rgb.core_kwargs.backbone_kwargs.pretrained = False
        rgb.core_kwargs.backbone_kwargs.input_coord_conv = False
        rgb.core_kwargs.pool_class = "SpatialSoftmax"
        rgb.core_kwargs.pool_kwargs.num_kp = 32
        rgb.core_kwargs.pool_kwargs.learnable_temperature = False
        rgb.core_kwargs.pool_kwargs.temperature = 1.0
        rgb.core_kwargs.pool_kwargs.noise_std = 0.0
        rgb.obs_randomizer_class = "CropRandomizer"
        rgb.obs_randomizer_kwargs.crop_height = 76
        rgb.obs_randomizer_kwargs.crop_width = 76
        rgb.obs_randomizer_kwargs.num_crops = 1
        rgb.obs_randomizer_kwargs.pos_enc = False
    config.lock()
    return config


def _check_dataset(dataset: Path, keys: list[str]) -> None:
    import h5py

    if not dataset.is_file():
        raise FileNotFoundError(f"--dataset {dataset} does not exist")
    with h5py.File(dataset, "r") as f:
        demos = sorted(f["data"].keys()) if "data" in f else []
        if not demos:
            raise ValueError(f"{dataset} holds no demos under data/")
        missing = [k for k in keys if f"obs/{k}" not in f[f"data/{demos[0]}"]]
    if missing:
        hint = (
            " (collect with `stablenode collect --wrist-camera`)"
            if "robot0_eye_in_hand_image" in missing
            else ""
        )
        raise ValueError(f"{dataset}: {demos[0]} has no obs {', '.join(missing)}{hint}")


def copy_small_records(run: str | os.PathLike[str], records: str | os.PathLike[str]) -> Path:
    """Copies a run's small records (everything but weights) into ``records``; returns it.
    ``records`` becomes this run's: checkpoint sidecars there that the run does not have (an
    earlier run's, restarted from step 0) are removed, so its records never mix two runs. A
    sidecar written without its checkpoint's size and SHA-256 gets them in the copy."""
    import shutil

    run, records = Path(run), Path(records)
    (records / "models").mkdir(parents=True, exist_ok=True)
    for name in ("meta.json", "config.json", "log.jsonl"):
        if (run / name).exists():
            shutil.copyfile(run / name, records / name)
    sidecars = {p.name: p for p in (run / "models").glob("model_step_*.json")}
    for stale in (records / "models").glob("model_step_*.json"):
        if stale.name not in sidecars:
            stale.unlink()
    for name, sidecar in sidecars.items():
        saved, weights = json.loads(sidecar.read_text()), sidecar.with_suffix(".pth")
        if "sha256" not in saved and weights.exists():  # a sidecar from before they were kept
            write_json(
                records / "models" / name, saved | _file_facts(weights), indent=1, newline=True
            )
        else:
            shutil.copyfile(sidecar, records / "models" / name)
    return records


def _file_facts(weights: Path) -> dict[str, Any]:
    """What a checkpoint's sidecar says of its file: its size and SHA-256."""
    return {"bytes": weights.stat().st_size, "sha256": file_sha256(weights)}


def train_bc_rnn(
    dataset: str | os.PathLike[str],
    out: str | os.PathLike[str],
    kind: str = "image",
    *,
    cpu_hours: float | None = None,
    steps: int | None = None,
    save_minutes: float = 30.0,
    log_steps: int = 50,
    resume: bool = False,
    threads: int = 1,
    seed: int = 1,
    backbone: str | None = None,
    filter_key: str | None = None,
    progress: bool = True,
    records: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Trains (or resumes) robomimic's BC-RNN on ``dataset`` into ``out`` (module docstring).

    Args:
        dataset: robomimic HDF5 file.
        out: Run folder (``meta.json``, ``config.json``, ``log.jsonl``, ``resume.pt``,
            ``models/``).
        kind: ``"image"`` or ``"low_dim"``.
        cpu_hours: Stop once training has used this many CPU-hours (all runs together).
        steps: Stop after this many gradient steps. At least one of the two is needed.
        save_minutes: Training minutes (wall clock) between checkpoints.
        log_steps: Gradient steps per ``log.jsonl`` line (and per ``run_epoch`` call).
        resume: Continue from ``out/resume.pt`` (it must exist); else ``out`` must hold no run.
        threads: torch threads.
        seed: robomimic's ``train.seed``.
        backbone: The image backbone (:func:`bc_rnn_config`).
        filter_key: Train on ``mask/<filter_key>`` demos only (:func:`bc_rnn_config`).
        progress: Print a line per ``log_steps``.
        records: A folder (e.g. under ``eval/results/``) that receives a copy of the run's
            small records (``meta.json``, ``config.json``, ``log.jsonl``, the checkpoints'
            ``.json`` sidecars) at every checkpoint, so the curve survives the run's machine.

    Returns:
        The last ``log.jsonl`` record.
    """
    import torch

    if cpu_hours is None and steps is None:
        raise ValueError("give --cpu-hours or --steps (where the run ends)")
    if cpu_hours is not None and not (math.isfinite(cpu_hours) and cpu_hours > 0):
        raise ValueError(f"cpu_hours must be > 0, got {cpu_hours!r}")
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    if not save_minutes > 0 or log_steps < 1 or threads < 1:
        raise ValueError("save_minutes must be > 0, log_steps and threads >= 1")
    dataset, out = Path(dataset), Path(out)
    state_path = out / "resume.pt"
    if resume and not state_path.exists():
        if (out / "meta.json").exists():
            raise ValueError(f"{out} holds a run without resume.pt; use another --out")
        resume = False  # nothing to resume yet: a fresh run
    if not resume and (out / "meta.json").exists():
        raise ValueError(f"{out} already holds a run; pass --resume or use another --out")
    rm = robomimic_modules()
    config = bc_rnn_config(
        dataset, kind, out=out, backbone=backbone, filter_key=filter_key, seed=seed
    )
    _check_dataset(dataset, list(config.all_obs_keys))
    ObsUtils, FileUtils, TrainUtils = rm["ObsUtils"], rm["FileUtils"], rm["TrainUtils"]
    LogUtils = rm["LogUtils"]
    torch.set_num_threads(threads)
    # robomimic draws from the global generators, which its own train.py seeds so.
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)
    random.seed(seed)
    ObsUtils.initialize_obs_utils_with_config(config)
    env_meta = FileUtils.get_env_metadata_from_dataset(dataset_path=str(dataset))
    shape_meta = FileUtils.get_shape_metadata_from_dataset(
        dataset_path=str(dataset), all_obs_keys=config.all_obs_keys, verbose=False
    )
    model = rm["algo_factory"](
        algo_name=config.algo_name,
        config=config,
        obs_key_shapes=shape_meta["all_shapes"],
        ac_dim=shape_meta["ac_dim"],
        device=torch.device("cpu"),
    )
    meta = {
        "kind": kind,
        "backbone": config.observation.encoder.rgb.core_kwargs.backbone_class
        if SETTINGS[kind]["rgb"]
        else None,
        "torchvision": rm["torchvision"],
        "dataset": str(dataset),
        "filter_key": filter_key,
        "seed": seed,
        "threads": threads,
        "parameters": sum(p.numel() for p in model.nets.parameters()),
    }
    step, cpu_s, wall_s = 0, 0.0, 0.0
    if resume:
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        if state["meta"]["kind"] != kind or state["meta"]["backbone"] != meta["backbone"]:
            raise ValueError(f"{state_path} is a {state['meta']} run, not {kind}/{backbone}")
        model.deserialize(state["model"])
        for k, opt in model.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        for k, sched in model.lr_schedulers.items():
            if sched is not None:
                sched.load_state_dict(state["lr_schedulers"][k])
        step, cpu_s, wall_s = state["step"], state["cpu_s"], state["wall_s"]
        # the lines a stopped run logged after its last save are trained and logged again:
        # drop them (and what earlier stops left twice: the retrained line stands)
        kept = {r["step"]: r for r in read_jsonl(out / "log.jsonl") if r["step"] <= step}
        (out / "log.jsonl").write_text("".join(json.dumps(kept[k]) + "\n" for k in sorted(kept)))
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])  # noqa: NPY002
    else:
        out.mkdir(parents=True, exist_ok=True)
        (out / "models").mkdir(exist_ok=True)
        write_json(out / "meta.json", meta, indent=1, newline=True)
        write_json(out / "config.json", json.loads(config.dump()), indent=1, newline=True)
    with contextlib.nullcontext() if progress else LogUtils.silence_stdout():  # its load bar
        trainset = TrainUtils.dataset_factory(config, obs_keys=shape_meta["all_obs_keys"])
    sampler = trainset.get_dataset_sampler()
    loader = torch.utils.data.DataLoader(
        trainset,
        sampler=sampler,
        batch_size=config.train.batch_size,
        shuffle=sampler is None,
        num_workers=0,
        drop_last=True,
    )
    epoch_steps = SETTINGS[kind]["epoch_steps"]

    def done() -> bool:
        return (steps is not None and step >= steps) or (
            cpu_hours is not None and cpu_s >= cpu_hours * 3600
        )

    def save() -> None:
        weights = out / "models" / f"model_step_{step:07d}.pth"
        TrainUtils.save_model(
            model=model,
            config=config,
            env_meta=env_meta,
            shape_meta=shape_meta,
            ckpt_path=str(weights),
        )
        times = {"step": step, "cpu_s": round(cpu_s, 1), "wall_s": round(wall_s, 1)}
        write_json(
            weights.with_suffix(".json"),
            {**times, **_file_facts(weights), **meta},
            indent=1,
            newline=True,
        )
        state = {
            "meta": meta,
            "model": model.serialize(),
            "optimizers": {k: o.state_dict() for k, o in model.optimizers.items()},
            "lr_schedulers": {
                k: s.state_dict() for k, s in model.lr_schedulers.items() if s is not None
            },
            "step": step,
            "cpu_s": cpu_s,
            "wall_s": wall_s,
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": np.random.get_state(),  # noqa: NPY002
        }
        tmp = state_path.with_suffix(".tmp")
        torch.save(state, tmp)
        os.replace(tmp, state_path)
        if records is not None:
            copy_small_records(out, records)

    last: dict[str, Any] = {}
    last_save = wall_s
    with open_jsonl(out / "log.jsonl") as log:
        while not done():
            n = log_steps if steps is None else min(log_steps, steps - step)
            n = min(n, epoch_steps - step % epoch_steps)  # chunks end on epoch boundaries
            epoch = step // epoch_steps + 1  # robomimic's epochs count from 1
            c0, w0 = time.process_time(), time.perf_counter()
            # robomimic's progress bars go to stdout; without progress they are silenced
            with contextlib.nullcontext() if progress else LogUtils.silence_stdout():
                info = TrainUtils.run_epoch(
                    model=model, data_loader=loader, epoch=epoch, num_steps=n
                )
            cpu_s += time.process_time() - c0
            wall_s += time.perf_counter() - w0
            step += n
            if step % epoch_steps == 0:
                model.on_epoch_end(epoch)
            last = {
                "step": step,
                "epoch": epoch,
                "loss": round(float(info["Loss"]), 5),
                "cpu_s": round(cpu_s, 1),
                "wall_s": round(wall_s, 1),
                "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            }
            append_jsonl(log, last, fsync=False)
            if progress:
                print(
                    f"bc-rnn {kind}: step {step}, loss {last['loss']:.4f}, "
                    f"{cpu_s / 3600:.2f} CPU-h",
                    flush=True,
                )
            if wall_s - last_save >= save_minutes * 60 or done():
                save()
                last_save = wall_s
    return last
