"""Data-parallel training: `stablenode train` under torchrun, and `fit` in a gloo process group,
against the same training in one process (no GPU needed)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from subprocess import PIPE

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from test_lift_model import train_argv, write_synthetic_file

from stablenode_policy import MLP, ConvexLyapunov, StableDynamics, StableNODE
from stablenode_policy.checkpoint import load_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.train import TrainConfig, fit

pytestmark = pytest.mark.skipif(not dist.is_available(), reason="no torch.distributed")
TIMEOUT = 180  # s, for a job of several processes, which would hang if one of them did


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback(monkeypatch):
    """Keep gloo on the loopback interface (the host name may resolve to another one)."""
    if sys.platform.startswith("linux") and "GLOO_SOCKET_IFNAME" not in os.environ:
        monkeypatch.setenv("GLOO_SOCKET_IFNAME", "lo")
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _torchrun(*argv: str, nproc: int = 2) -> str:
    """``torchrun --nproc-per-node nproc -m stablenode_policy.cli *argv`` on loopback; its
    output."""
    torchrun = [sys.executable, "-m", "torch.distributed.run", f"--nproc-per-node={nproc}"]
    torchrun += ["--master-addr=127.0.0.1", f"--master-port={_free_port()}"]
    cli = ["-m", "stablenode_policy.cli", *argv]
    proc = subprocess.Popen(
        [*torchrun, *cli], stdout=PIPE, stderr=PIPE, text=True, start_new_session=True
    )
    try:
        stdout, stderr = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the launcher and its workers
        stdout, stderr = proc.communicate()
    assert proc.returncode == 0, stdout + stderr
    return stdout


@pytest.mark.slow
def test_torchrun_trains_as_one_process_does(tmp_path, loopback):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 5)
    # batch 3 over 2 ranks: shards of 2 and 1
    assert cli_main(train_argv(data, tmp_path / "one", 3)) == 0
    two = _torchrun(*train_argv(data, tmp_path / "two", 2, "--checkpoint-every", "1"))
    # resumed under torchrun: every rank reads the checkpoint rank 0 wrote
    two_more = _torchrun(*train_argv(data, tmp_path / "two", 3, "--resume"))
    for stdout in (two, two_more):  # only rank 0 prints
        assert stdout.count("wrote") == 1, stdout
    assert sorted(os.listdir(tmp_path / "two")) == ["loss.png", "metrics.jsonl", "model.pt"]

    a = load_checkpoint(tmp_path / "one" / "model.pt", kind="lift")
    b = load_checkpoint(tmp_path / "two" / "model.pt", kind="lift")
    assert a["step"] == b["step"] == 3
    np.testing.assert_allclose(b["losses"], a["losses"], rtol=1e-5)
    # Adam's first moment: the gradients of the full-batch loss, averaged over the steps
    moments_a, moments_b = a["optimizer"]["state"], b["optimizer"]["state"]
    assert moments_a.keys() == moments_b.keys()
    for i in moments_a:
        m_a, m_b = moments_a[i]["exp_avg"], moments_b[i]["exp_avg"]
        torch.testing.assert_close(m_b, m_a, rtol=1e-5, atol=1e-6)
    # Adam's step m / sqrt(v) does not depend on the gradient's scale, so it turns float
    # round-off in the few gradients that are ~0 (first-layer ICNN biases, ~1e-6) into steps
    # of their own: most weights agree to round-off, all within what Adam's steps can differ
    # by. One step moves a weight by at most lr (1 - beta1) / sqrt(1 - beta2) (Kingma and Ba,
    # sec. 2.1), so two runs of 3 steps differ by at most 6 times that.
    lr = a["train_config"]["lr"]
    bound = 2 * a["step"] * lr * (1 - 0.9) / (1 - 0.999) ** 0.5
    close = far = 0
    for name, w_a in a["state_dict"].items():
        w_b = b["state_dict"][name]
        torch.testing.assert_close(w_b, w_a, rtol=0, atol=bound)
        close += int(torch.isclose(w_b, w_a, rtol=0, atol=1e-5).sum())
        far += w_a.numel()
    assert close >= 0.99 * far


def _fit_rank(rank: int, world: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        torch.save(_fit_tiny(), f"{out}.{rank}")
        try:
            _fit_tiny(batch_size=1)
        except ValueError as e:
            torch.save(str(e), f"{out}.error.{rank}")
    finally:
        dist.destroy_process_group()


def _noise(y: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    return y + 0.05 * torch.randn(y.shape, generator=gen, dtype=y.dtype)


def _fit_tiny(batch_size: int = 3) -> dict:
    """A tiny identity-input StableNODE fitted with SGD in float64 (so that weights, not only
    gradients, compare to round-off), with augmentation and padded demos."""
    torch.set_default_dtype(torch.float64)
    torch.manual_seed(0)
    dyn = StableDynamics(MLP(2, 2, (8,)), ConvexLyapunov(2, torch.zeros(2), (8,)))
    model = StableNODE(dyn, method="euler")
    t = torch.linspace(0, 1, 6)
    x0 = torch.randn(5, 2)
    demos = x0[:, None, :] * torch.exp(-2 * t)[None, :, None]
    mask = torch.ones(5, 6, dtype=torch.bool)
    mask[1, 4:] = mask[3, 5:] = False
    config = TrainConfig(steps=3, lr=0.05, batch_size=batch_size, k=1.0, seed=3)
    seen: list[float] = []
    losses = fit(
        model,
        x0,
        demos,
        t,
        config,
        demo_mask=mask,
        progress=False,
        on_step=lambda step, loss: seen.append(loss),
        optimizer=torch.optim.SGD(model.parameters(), lr=config.lr),
        augment=_noise,
    )
    assert seen == losses
    return {"losses": losses, "state_dict": model.state_dict()}


@pytest.mark.slow
def test_fit_in_a_process_group_equals_one_process(tmp_path, loopback):
    out = str(tmp_path / "result")
    ranks = mp.spawn(_fit_rank, args=(2, str(tmp_path / "store"), out), nprocs=2, join=False)
    deadline = time.monotonic() + TIMEOUT
    while not ranks.join(timeout=1):  # raises if a rank failed
        if time.monotonic() > deadline:
            for process in ranks.processes:
                process.kill()
            pytest.fail(f"the ranks did not finish in {TIMEOUT} s")
    old = torch.get_default_dtype()
    try:
        single = _fit_tiny()
    finally:
        torch.set_default_dtype(old)
    for rank in (0, 1):
        shared = torch.load(f"{out}.{rank}", weights_only=True)
        np.testing.assert_allclose(shared["losses"], single["losses"], rtol=1e-12)
        for name, value in single["state_dict"].items():
            torch.testing.assert_close(shared["state_dict"][name], value, rtol=1e-10, atol=1e-12)
        error = torch.load(f"{out}.error.{rank}", weights_only=True)
        assert "2 processes cannot share batches of 1 demos" in error


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is available")
def test_cuda_without_a_gpu_is_a_clear_error(tmp_path, capsys):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 4)
    assert cli_main(train_argv(data, tmp_path / "run", 1, "--device", "cuda")) == 2
    assert "--device cuda, but torch.cuda.is_available() is False" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
