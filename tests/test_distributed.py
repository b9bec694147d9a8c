"""Data-parallel training for real, on CPU: two gloo processes launched by torchrun train the
tiny preset and end where one process on the same global batch ends; a two-process run
resumes from a one-process checkpoint.

"Where one process ends" up to float summation order, and this network at its random
initialisation amplifies that order a lot: merely permuting the 4 samples of a batch in ONE
process changes its gradients by 2.2 % (median over the parameter tensors; measured when
this test was written), through the order-dependent pieces of the graph (point sorting,
prefix sums, unique / one-hot instance grouping). Two processes differ from one by about
the same (3.1 %). The test therefore trains with SGD (updates proportional to gradients;
Adam's normalisation turns such differences into full-size steps) at a small learning rate
and compares the weight UPDATE of one step: same direction (cosine > 0.99), difference
under 10 % of its norm (3.7 % measured; a missing gradient average would give 100 %)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from superfusion.export.distributed import DistInfo, shard_batches


def test_shards_cover_every_global_batch_in_order():
    import numpy as np

    order = np.arange(11)
    a = shard_batches(order, 4, DistInfo(0, 2, 0))
    b = shard_batches(order, 4, DistInfo(1, 2, 0))
    assert a == [[0, 1], [4, 5], [8, 9]] and b == [[2, 3], [6, 7], [10]]
    assert shard_batches(order, 4, DistInfo(1, 2, 0), skip_batches=2) == [[10]]


def _train_argv(data, out, steps, extra=()):
    return ["train", "--preset", "tiny", "--dataroot", str(data), "--out", str(out), "--batch-size", "4",
            "--max-steps", str(steps), "--epochs", "3", "--workers", "0", "--threads", "1", "--no-progress",
            "--precision", "fp32", "--bn-recalibrate", "0", "--optimizer", "sgd", "--lr", "0.0001",
            "--momentum", "0.0", "--schedule", "none", "--warmup-steps", "0", "--seed", "3", *extra]


def _initial_weights():
    from superfusion.export.model import build_model
    from superfusion.export.train import seed_everything
    from superfusion.runtime.config import preset

    seed_everything(3)
    m = build_model(preset("tiny", "superfusion"))
    return {k: v.double() for k, v in m.state_dict().items() if v.is_floating_point() and "running" not in k}


def _one(argv):
    from superfusion.cli.main import main

    assert main(argv) == 0


def _two(argv, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "superfusion.cli.main", *argv]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return p.stdout + p.stderr


def _weights(path):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    return ck, {k: v.double() for k, v in ck["model"].items() if v.is_floating_point() and "running" not in k}


def _same_updates(w0: dict, a: dict, b: dict) -> None:
    assert a.keys() == b.keys() == w0.keys()
    da = torch.cat([(a[k] - w0[k]).reshape(-1) for k in w0])
    db = torch.cat([(b[k] - w0[k]).reshape(-1) for k in w0])
    cos = float(da @ db / (da.norm() * db.norm()))
    rel = float((da - db).norm() / da.norm())
    assert da.norm() > 0 and cos > 0.99 and rel < 0.1, (cos, rel)


@pytest.mark.slow
def test_two_gloo_processes_equal_one_and_resume_across_world_sizes(sim_small, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    _one(_train_argv(sim_small, one, 1))
    log = _two(_train_argv(sim_small, two, 1), tmp_path)
    assert "data-parallel: 2 processes (gloo), global batch 4" in log
    ck1, w1 = _weights(one / "checkpoint.pt")
    ck2, w2 = _weights(two / "checkpoint.pt")
    assert ck1["step"] == ck2["step"] == 1
    w0 = _initial_weights()
    _same_updates(w0, w1, w2)  # same data order, same initial weights: the same training, to float order
    # a one-process checkpoint continued by two processes = continued by one
    import shutil

    cont1, cont2 = tmp_path / "cont1", tmp_path / "cont2"
    shutil.copytree(one, cont1)
    shutil.copytree(one, cont2)
    _one(_train_argv(sim_small, cont1, 2, ["--resume"]))
    log = _two(_train_argv(sim_small, cont2, 2, ["--resume"]), tmp_path)
    assert "resumed from" in log
    ck3, w3 = _weights(cont1 / "checkpoint.pt")
    ck4, w4 = _weights(cont2 / "checkpoint.pt")
    assert ck3["step"] == ck4["step"] == 2
    _same_updates(w1, w3, w4)  # the second step, taken by one process and by two


def _workers(out) -> list[int]:
    """PIDs of the training processes (not torchrun itself) writing to ``out``."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if str(out).encode() in cmd and b"superfusion.cli.main" in cmd and b"torch.distributed.run" not in cmd:
            pids.append(int(d))
    return pids


@pytest.mark.slow
def test_one_rank_dying_takes_the_others_down_and_leaves_a_good_checkpoint(sim_small, tmp_path):
    import signal
    import time

    out = tmp_path / "run"
    argv = _train_argv(sim_small, out, 400)
    argv[argv.index("--epochs") + 1] = "200"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                             "-m", "superfusion.cli.main", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=env, cwd=tmp_path)
    try:
        deadline = time.time() + 300
        while not (out / "val_epoch_2.json").is_file() and time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
        assert (out / "val_epoch_2.json").is_file(), "training did not start"
        pids = _workers(out)
        assert len(pids) == 2, pids
        os.kill(pids[-1], signal.SIGKILL)
        t0 = time.time()
        rc = proc.wait(timeout=60)
        assert rc != 0 and time.time() - t0 < 30
        time.sleep(1.0)
        assert not _workers(out)  # no rank left behind
    finally:
        if proc.poll() is None:
            proc.kill()
    ck = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)  # written atomically: whole
    assert ck["step"] >= 2
