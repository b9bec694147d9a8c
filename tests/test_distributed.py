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


# --- validation, time limit, resume and failures under data-parallel training (issue 30) ---------


def test_validation_parts_are_whole_batches_of_the_one_process_order():
    from superfusion.export.train import val_part

    assert [val_part(11, 4, DistInfo(r, 2, 0)) for r in (0, 1)] == [range(0, 8), range(8, 11)]
    assert [val_part(6, 4, DistInfo(r, 2, 0)) for r in (0, 1)] == [range(0, 4), range(4, 6)]
    # fewer batches than ranks: the last rank has none (it still enters the exchange)
    assert [val_part(3, 4, DistInfo(r, 2, 0)) for r in (0, 1)] == [range(0, 3), range(0)]
    assert [list(val_part(7, 2, DistInfo(r, 3, 0))) for r in range(3)] == [[0, 1, 2, 3], [4, 5], [6]]


def test_iou_accumulators_merge_to_the_accumulator_of_all_frames():
    import numpy as np

    from superfusion.evaluation.iou import IoUAccumulator
    from superfusion.runtime.config import preset
    from superfusion.runtime.errors import InputError

    grid = preset("tiny").grid
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 4, grid.shape), rng.integers(0, 4, grid.shape)) for _ in range(5)]
    whole, a, b = IoUAccumulator(grid), IoUAccumulator(grid), IoUAccumulator(grid)
    for k, (p, g) in enumerate(frames):
        whole.add(p, g)
        (a if k < 2 else b).add(p, g)
    assert a.merge(b) is a and a.result() == whole.result() and a.frames == 5
    with pytest.raises(InputError, match="other"):
        a.merge(object())  # type: ignore[arg-type]


def test_together_in_one_process_runs_the_part_and_raises_its_error():
    from superfusion.export.distributed import together

    assert together(lambda: 7, DistInfo(), "x") == [7]

    def boom():
        raise ValueError("bad part")

    with pytest.raises(ValueError, match="bad part"):
        together(boom, DistInfo(), "x")


def test_data_parallel_settings_that_would_leave_a_rank_waiting_are_refused(sim_small, tmp_path, monkeypatch):
    from superfusion.export.data import MapDataset
    from superfusion.export.train import TrainConfig, fit
    from superfusion.runtime.config import preset
    from superfusion.runtime.errors import ConfigError

    class NoMerge:
        def add(self, p, g):
            pass

        def result(self):
            return {}

    cfg = preset("tiny")
    ds = MapDataset(sim_small, "v1.0-mini", _tokens(sim_small), cfg, tmp_path / "cache")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(ConfigError, match=r"make_metrics: .*merge\(other\)"):
        fit(cfg, ds, ds, tmp_path / "o", TrainConfig(epochs=1, batch_size=2, progress=False), make_metrics=NoMerge,
            log=lambda s: None)
    # 6 samples in global batches of 5: the last one (1 sample) cannot be shared by 2 processes
    with pytest.raises(ConfigError, match="--batch-size 5: the last global batch of the 6 training samples would "
                                          "have 1, fewer than the 2 processes"):
        fit(cfg, ds, None, tmp_path / "o", TrainConfig(epochs=1, batch_size=5, progress=False), log=lambda s: None)


def _tokens(root):
    from superfusion.datasets.nuscenes import NuScenesReader

    r = NuScenesReader(root)
    return r.sample_tokens(scenes=r.scenes())


def _val_argv(data, out, extra=()):
    """The issue's command: the default recipe (Adam, cosine, BatchNorm re-estimated before
    each validation), every scene in both the train and the val set (6 samples: 2 steps of 4
    per epoch; validation batches [0:4] on rank 0 and [4:6] on rank 1)."""
    from superfusion.datasets.nuscenes import NuScenesReader

    scenes = NuScenesReader(data).scenes()
    return ["train", "--preset", "tiny", "--dataroot", str(data), "--out", str(out), "--train-scenes", *scenes,
            "--val-scenes", *scenes, "--epochs", "2", "--batch-size", "4", "--workers", "0", "--threads", "1",
            "--no-progress", "--precision", "fp32", "--seed", "3", *extra]


def _records(out):
    import json

    return [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_ranks_validate_as_one_process_stop_on_time_together_and_resume_bit_exact(sim_small, tmp_path):
    import json

    from superfusion.evaluation.iou import IoUAccumulator
    from superfusion.export.data import MapDataset, make_loader
    from superfusion.export.losses import SuperFusionLoss
    from superfusion.export.train import evaluate, model_from_checkpoint, recipe
    from superfusion.runtime.jsonable import jsonable

    a, b = tmp_path / "a", tmp_path / "b"
    _two(_val_argv(sim_small, a), tmp_path)  # used to hang both ranks for the gloo timeout
    ra = _records(a)
    assert [r["epoch"] for r in ra] == [1, 2] and all(r["val"]["samples"] == 6 for r in ra)
    # the same validation in one process, on the weights that validated (saved after it)
    model, cfg = model_from_checkpoint(a / "checkpoint.pt")
    ds = MapDataset(sim_small, "v1.0-mini", _tokens(sim_small), cfg, a / "cache")
    criterion = SuperFusionLoss(recipe("default").loss, depth_supervision=cfg.depth_supervision)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the ranks (--threads 1)
    try:
        one = evaluate(model, make_loader(ds, 4, 0, False, 0), criterion, "cpu", lambda: IoUAccumulator(cfg.grid))
    finally:
        torch.set_num_threads(threads)
    one = json.loads(json.dumps(jsonable(one)))
    assert one["iou"] == ra[-1]["val"]["iou"]  # every class, every interval, exactly
    assert one["iou"]["mean"]["all"] > 0  # (not a trivial all-background match)
    assert one["loss"] == pytest.approx(ra[-1]["val"]["loss"], rel=1e-12)

    # a time limit reached at once: both ranks stop after step 1, validate, write a checkpoint
    log = _two(_val_argv(sim_small, b, ["--time-limit-min", "1e-7"]), tmp_path)
    assert "time limit of 0 s reached at step 1" in log
    ck = torch.load(b / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert (ck["epoch"], ck["step"], ck["step_in_epoch"]) == (0, 1, 1)
    rb = _records(b)
    assert len(rb) == 1 and rb[0]["partial"] and rb[0]["val"]["samples"] == 6
    # resumed by two ranks: the uninterrupted run's weights, bit for bit, and its last validation
    log = _two(_val_argv(sim_small, b, ["--resume"]), tmp_path)
    assert "resumed from" in log
    wa = torch.load(a / "checkpoint.pt", map_location="cpu", weights_only=False)
    wb = torch.load(b / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert wa["step"] == wb["step"] == 4
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
    rb = _records(b)
    assert [r["epoch"] for r in rb] == [1, 1, 2]
    assert rb[-1]["val"]["loss"] == ra[-1]["val"]["loss"] and rb[-1]["val"]["iou"] == ra[-1]["val"]["iou"]


_FAILING_RANK = '''
import json, os, sys, time
from pathlib import Path

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.evaluation.iou import IoUAccumulator
from superfusion.export.data import MapDataset
from superfusion.export.train import TrainConfig, fit
from superfusion.runtime.config import preset

data, out = sys.argv[1], Path(sys.argv[2])
rank = int(os.environ["RANK"])
cfg = preset("tiny")
r = NuScenesReader(data)
ds = MapDataset(data, "v1.0-mini", r.sample_tokens(scenes=r.scenes()), cfg, out / "cache")


class FailsOnRank1(IoUAccumulator):
    def add(self, p, g):
        if rank == 1:
            (out / "raised").write_text(str(time.time()))
            raise ValueError("injected failure in validation")
        super().add(p, g)


try:
    fit(cfg, ds, ds, out, TrainConfig(epochs=1, batch_size=4, workers=0, threads=1, precision="fp32",
                                      bn_recalibrate=0, progress=False),
        make_metrics=lambda: FailsOnRank1(cfg.grid), log=lambda s: None)
except Exception as e:
    (out / f"ended_{rank}.json").write_text(json.dumps({"t": time.time(), "error": f"{type(e).__name__}: {e}"}))
    raise
'''


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_rank_raising_in_validation_stops_the_others_within_seconds(sim_small, tmp_path):
    import json
    import time

    script = tmp_path / "failing_rank.py"
    script.write_text(_FAILING_RANK)
    out = tmp_path / "run"
    out.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script),
           str(sim_small), str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    t_end = time.time()
    assert p.returncode != 0
    raised = float((out / "raised").read_text())
    e0 = json.loads((out / "ended_0.json").read_text())  # rank 0 ended by itself, not killed by torchrun
    e1 = json.loads((out / "ended_1.json").read_text())
    assert e1["error"] == "ValueError: injected failure in validation"
    assert e0["error"].startswith("RankFailed: validation failed on rank 1: ValueError: injected failure"), e0
    # rank 0 stopped as soon as it had finished its own part (a batch), not at the gloo timeout
    # (10 min) nor at torchrun's SIGKILL of a rank stuck in a collective (30 s after SIGTERM)
    assert e0["t"] - raised < 20, e0["t"] - raised
    assert t_end - raised < 60, t_end - raised
    assert "Unable to shutdown process" not in p.stderr
