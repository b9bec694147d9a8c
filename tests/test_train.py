"""`superfusion train` on a tiny simulated dataset: checkpoint + metrics, exact resume,
the cache, and worker-independent batches."""
import json

import pytest
import torch

from superfusion.cli.main import main
from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.export.augment import AugmentConfig
from superfusion.export.data import MapDataset, build_cache, load_sample, make_loader
from superfusion.export.train import TrainConfig, fit, load_checkpoint, markdown_iou, model_from_checkpoint
from superfusion.runtime.config import ModelConfig, preset
from superfusion.runtime.errors import ConfigError, ModelError


@pytest.fixture(scope="session")
def simroot(tmp_path_factory):
    from superfusion.datasets.sim.simulate import simulate

    root = tmp_path_factory.mktemp("trainsim")
    simulate(root, n_scenes=2, n_samples=3, sweeps_per_sample=3, progress=False, image_size=(480, 270))
    return root


@pytest.fixture(scope="session")
def cache_root(tmp_path_factory):
    return tmp_path_factory.mktemp("traincache")


def _sets(simroot, cache_root, cfg, augment=True):
    r = NuScenesReader(simroot)
    scenes = r.scenes()
    train = MapDataset(simroot, "v1.0-mini", r.sample_tokens(scenes=scenes[:1]), cfg, cache_root,
                       AugmentConfig(enabled=augment), seed=0)
    val = MapDataset(simroot, "v1.0-mini", r.sample_tokens(scenes=scenes[1:]), cfg, cache_root, None, seed=0)
    return train, val


def _iou():
    from superfusion.evaluation.iou import IoUAccumulator

    return IoUAccumulator(preset("tiny").grid)


def test_cli_two_steps_write_checkpoint_and_metrics(simroot, cache_root, tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--config", "tiny", "--dataroot", str(simroot), "--out", str(out), "--epochs", "1",
               "--batch-size", "2", "--workers", "1", "--cache-dir", str(cache_root), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| divider |" in text and "0-30 m" in text  # the Markdown IoU table
    ck = load_checkpoint(out / "checkpoint.pt")
    assert {"model", "optimizer", "epoch", "step", "rng", "config", "train_config"} <= set(ck)
    assert ck["epoch"] == 1 and ck["step"] == 2 and ck["step_in_epoch"] == 0
    lines = [json.loads(s) for s in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(lines) == 1 and lines[0]["epoch"] == 1
    assert {"seg", "instance", "direction", "depth", "total"} <= set(lines[0]["train"])
    iou = lines[0]["val"]["iou"]
    assert set(iou) == {"divider", "ped_crossing", "boundary", "mean"}
    assert set(iou["boundary"]) == {"0-30", "30-60", "60-90", "all"}
    assert json.loads((out / "val_epoch_1.json").read_text())["epoch"] == 1
    assert (out / "best.pt").is_file()
    model, cfg = model_from_checkpoint(out / "best.pt")
    assert cfg.preset == "tiny" and not model.training
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_resume_continues_to_the_same_weights_bit_for_bit(simroot, cache_root, tmp_path):
    cfg = preset("tiny")
    train, val = _sets(simroot, cache_root, cfg)
    tc = dict(epochs=2, batch_size=2, workers=0, seed=1, progress=False, schedule="cosine", threads=1)
    a = fit(cfg, train, val, tmp_path / "a", TrainConfig(**tc), make_metrics=_iou, log=lambda s: None)
    assert a["step"] == 4
    # interrupted mid-epoch 2 (step 3 of 4), then resumed
    b1 = fit(cfg, train, val, tmp_path / "b", TrainConfig(**tc, max_steps=3), make_metrics=_iou, log=lambda s: None)
    assert b1["stopped_at_step"] == 3
    ck = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert (ck["epoch"], ck["step"], ck["step_in_epoch"]) == (1, 3, 1)
    b2 = fit(cfg, train, val, tmp_path / "b", TrainConfig(**tc), make_metrics=_iou, resume=True, log=lambda s: None)
    assert b2["step"] == 4
    wa = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    wb = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    for k, v in wa["model"].items():
        assert torch.equal(v, wb["model"][k]), k
    ma = [json.loads(s) for s in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    mb = [json.loads(s) for s in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert ma[-1]["val"]["loss"] == mb[-1]["val"]["loss"]
    # a different model config cannot resume this run
    with pytest.raises(ConfigError, match="resume.*differs in .*variant"):
        fit(preset("tiny", "lidar_only"), train, val, tmp_path / "b", TrainConfig(**tc), resume=True,
            log=lambda s: None)
    with pytest.raises(ModelError, match="no checkpoint"):
        fit(cfg, train, val, tmp_path / "none", TrainConfig(**tc), resume=True, log=lambda s: None)
    # nor another precision (e.g. --precision auto resumed on a machine with other bf16 support)
    assert wb["precision"] in ("fp32", "bf16")
    other = "fp32" if wb["precision"] == "bf16" else "bf16"
    with pytest.raises(ConfigError, match=f"trained in {wb['precision']}, this run would train in {other}"):
        fit(cfg, train, val, tmp_path / "b", TrainConfig(**{**tc, "precision": other}), resume=True,
            log=lambda s: None)


def test_batches_do_not_depend_on_workers_and_cache_round_trips(simroot, cache_root):
    cfg = preset("tiny")
    train, _ = _sets(simroot, cache_root, cfg)
    assert build_cache(train, 0, progress=False) == 0 or not train.missing()
    s = load_sample(train.path(0))
    assert s["image"].shape == (cfg.image_size[1], cfg.image_size[0], 3)
    assert s["depth_target"].shape == cfg.feature_size and s["points"].shape[1] == 5
    b0 = next(iter(make_loader(train, 2, epoch=1, shuffle=True, workers=0, seed=3)))
    b1 = next(iter(make_loader(train, 2, epoch=1, shuffle=True, workers=1, seed=3)))
    assert b0[2]["tokens"] == b1[2]["tokens"]
    for k in b0[0]:
        assert torch.equal(b0[0][k], b1[0][k]), k
    for k in b0[1]:
        assert torch.equal(b0[1][k], b1[1][k]), k
    # another epoch draws another order / augmentation
    b2 = next(iter(make_loader(train, 2, epoch=2, shuffle=True, workers=0, seed=3)))
    assert any(not torch.equal(b0[0][k], b2[0][k]) for k in ("image", "point_features")) or \
        b0[2]["tokens"] != b2[2]["tokens"]


def test_image_size_flag_sets_the_network_input_and_names_bad_values(simroot, cache_root, tmp_path, capsys):
    """``--image-size WxH``: the model (and its checkpoint's config, which the export and the
    runtime read) takes that input size; a malformed or indivisible size is refused by name."""
    out = tmp_path / "run"
    base = ["train", "--preset", "tiny", "--dataroot", str(simroot), "--out", str(out), "--epochs", "1",
            "--batch-size", "2", "--workers", "0", "--cache-dir", str(cache_root), "--no-progress", "--max-steps", "1",
            "--bn-recalibrate", "0", "--precision", "fp32"]
    assert main(base + ["--image-size", "128x96"]) == 0
    cfg = ModelConfig.from_json(load_checkpoint(out / "checkpoint.pt")["config"])
    assert cfg.image_size == (128, 96) and cfg.preset == "tiny"
    for bad, why in (("128", "WIDTHxHEIGHT"), ("128x-4", "WIDTHxHEIGHT"), ("130x96", "divisible")):
        capsys.readouterr()
        assert main(base + ["--image-size", bad, "--out", str(tmp_path / bad)]) == 1
        err = capsys.readouterr().err
        assert "--image-size" in err and why in err and not (tmp_path / bad).exists()


def test_image_crop_flag_travels_in_the_checkpoint_and_names_bad_values(simroot, cache_root, tmp_path, capsys):
    """``--image-crop TOP BOTTOM`` lands in the checkpoint's config (so export, predict and the
    service crop as training did); the training samples are cut from that band; a reversed or
    out-of-range band, or a crop the public preprocessing cannot take, is refused by name."""
    from superfusion.export.data import CacheSpec

    out = tmp_path / "run"
    base = ["train", "--preset", "tiny", "--dataroot", str(simroot), "--out", str(out), "--epochs", "1",
            "--batch-size", "2", "--workers", "0", "--cache-dir", str(cache_root), "--no-progress", "--max-steps", "1",
            "--bn-recalibrate", "0", "--precision", "fp32"]
    assert main(base + ["--image-crop", "0.25", "0.75"]) == 0
    cfg = ModelConfig.from_json(load_checkpoint(out / "checkpoint.pt")["config"])
    assert cfg.image_crop == (0.25, 0.75) and cfg.preset == "tiny"
    assert CacheSpec.from_config(cfg).key() != CacheSpec.from_config(preset("tiny")).key()  # its own samples
    for bad, why in ((["0.8", "0.5"], "TOP < BOTTOM"), (["-0.1", "0.5"], "0 <= TOP"), (["0.2", "1.5"], "<= 1")):
        capsys.readouterr()
        assert main(base + ["--image-crop", *bad, "--out", str(tmp_path / "bad")]) == 1
        err = capsys.readouterr().err
        assert "--image-crop" in err and why in err and not (tmp_path / "bad").exists()
    capsys.readouterr()
    assert main(base + ["--preset", "public", "--image-crop", "0.2", "0.8", "--out", str(tmp_path / "pub")]) == 1
    err = capsys.readouterr().err
    assert "--image-crop" in err and "public" in err and not (tmp_path / "pub").exists()


def test_horizon_blur_flag_travels_in_the_checkpoint_and_names_bad_values(simroot, cache_root, tmp_path, capsys):
    """``--horizon-blur SIGMA`` lands in the checkpoint's config (which the export and the runtime
    read, so inference blurs as training did); a negative sigma is refused by the flag's name."""
    out = tmp_path / "run"
    base = ["train", "--preset", "tiny", "--dataroot", str(simroot), "--out", str(out), "--epochs", "1",
            "--batch-size", "2", "--workers", "0", "--cache-dir", str(cache_root), "--no-progress", "--max-steps", "1",
            "--bn-recalibrate", "0", "--precision", "fp32"]
    assert main(base + ["--horizon-blur", "4"]) == 0
    assert ModelConfig.from_json(load_checkpoint(out / "checkpoint.pt")["config"]).horizon_blur == 4.0
    capsys.readouterr()
    assert main(base + ["--horizon-blur", "-1", "--out", str(tmp_path / "bad")]) == 1
    err = capsys.readouterr().err
    assert "--horizon-blur" in err and ">= 0" in err and not (tmp_path / "bad").exists()


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="schedule"):
        TrainConfig(schedule="linear").validate()
    with pytest.raises(ConfigError, match="device"):
        TrainConfig(device="tpu").validate()
    table = markdown_iou({"divider": {"0-30": 0.5, "all": float("nan")}})
    assert "| divider | 50.0 | n/a |" in table


def test_bn_recalibration_sets_running_stats_to_the_batch_average():
    from superfusion.export.train import recalibrate_bn

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.bn = torch.nn.BatchNorm1d(3, momentum=0.1)

        def forward(self, x):
            return self.bn(x)

    net = Net()
    xs = [torch.randn(64, 3) * 4 + 2 for _ in range(3)]
    used = recalibrate_bn(net, [({"x": x}, None, None) for x in xs], 2, torch.device("cpu"))
    assert used == 2 and net.bn.momentum == 0.1
    assert torch.allclose(net.bn.running_mean, (xs[0].mean(0) + xs[1].mean(0)) / 2, atol=1e-5)


def test_time_limit_stops_with_a_validated_resumable_checkpoint(simroot, cache_root, tmp_path):
    cfg = preset("tiny")
    train, val = _sets(simroot, cache_root, cfg)
    s = fit(cfg, train, val, tmp_path / "t", TrainConfig(epochs=3, batch_size=2, workers=0, progress=False,
                                                         time_limit_s=1e-9), make_metrics=_iou, log=lambda m: None)
    assert s["stopped_at_step"] == 1
    ck = load_checkpoint(tmp_path / "t" / "checkpoint.pt")
    assert (ck["epoch"], ck["step"], ck["step_in_epoch"]) == (0, 1, 1)
    rec = json.loads((tmp_path / "t" / "metrics.jsonl").read_text().splitlines()[-1])
    assert rec["partial"] and "iou" in rec["val"]


def test_init_from_fine_tunes_from_another_runs_weights_and_refuses_another_config(simroot, cache_root, tmp_path,
                                                                                   capsys):
    """``--init-from CKPT``: the new run starts from that checkpoint's weights (a fresh optimiser,
    step 0), records where they came from, and refuses a checkpoint of another model config or a
    missing file by the flag's name."""
    base = ["train", "--preset", "tiny", "--dataroot", str(simroot), "--epochs", "1", "--batch-size", "2",
            "--workers", "0", "--cache-dir", str(cache_root), "--no-progress", "--max-steps", "1",
            "--bn-recalibrate", "0", "--precision", "fp32", "--variant", "lidar_only"]
    first = tmp_path / "first"
    assert main(base + ["--out", str(first), "--seed", "1"]) == 0
    a = load_checkpoint(first / "checkpoint.pt")
    tuned = tmp_path / "tuned"
    assert main(base + ["--out", str(tuned), "--seed", "2", "--init-from", str(first / "checkpoint.pt"),
                        "--lr", "1e-12"]) == 0
    assert "weights from" in capsys.readouterr().out
    b = load_checkpoint(tuned / "checkpoint.pt")
    assert b["step"] == 1 and ModelConfig.from_json(b["config"]).extra["init_from"] == str(first / "checkpoint.pt")
    convs = [k for k, v in a["model"].items() if k.endswith(".weight") and v.ndim == 4]
    assert convs and all(torch.allclose(a["model"][k], b["model"][k], atol=1e-8) for k in convs)
    fresh = tmp_path / "fresh"  # the same seed without it: other weights
    assert main(base + ["--out", str(fresh), "--seed", "2", "--lr", "1e-12"]) == 0
    c = load_checkpoint(fresh / "checkpoint.pt")
    assert not all(torch.allclose(a["model"][k], c["model"][k], atol=1e-8) for k in convs)
    capsys.readouterr()
    other = [x if x != "lidar_only" else "superfusion" for x in base]
    assert main(other + ["--out", str(tmp_path / "bad"), "--init-from", str(first / "checkpoint.pt")]) == 1
    err = capsys.readouterr().err
    assert "--init-from" in err and "variant" in err
    assert main(base + ["--out", str(tmp_path / "bad2"), "--init-from", str(tmp_path / "none.pt")]) == 1
    assert "--init-from" in capsys.readouterr().err


def test_a_world_rebuilt_in_place_is_not_read_from_a_stale_cache(tmp_path, monkeypatch):
    """Sample tokens name a sample, not its data: a world rebuilt at the same path with
    another simulator version keeps its tokens (physics 13 and 14 of one seed do), so the
    cache keeps a fingerprint of the files each sample was built from and rebuilds the ones
    whose files changed; a file written before fingerprints were kept is still read."""
    import numpy as np

    from superfusion.datasets.sim.simulate import simulate
    from superfusion.export.data import save_sample, source_stamp

    root, cache = tmp_path / "world", tmp_path / "cache"
    simulate(root, n_scenes=1, n_samples=2, sweeps_per_sample=2, progress=False, image_size=(480, 270), physics=13)
    r = NuScenesReader(root)
    tokens = r.sample_tokens()
    ds = MapDataset(root, "v1.0-mini", tokens, preset("tiny"), cache, None, seed=0)
    assert build_cache(ds, 0, progress=False) == len(tokens) and ds.missing() == []
    old = load_sample(ds.path(0))
    assert old["source_stamp"] == source_stamp(r, tokens[0])
    simulate(root, n_scenes=1, n_samples=2, sweeps_per_sample=2, progress=False, image_size=(480, 270), physics=14)
    r2 = NuScenesReader(root)
    assert r2.sample_tokens() == tokens  # the same tokens, other images
    assert ds.missing() == list(range(len(tokens)))
    new = MapDataset(root, "v1.0-mini", tokens, preset("tiny"), cache, None, seed=0).cached(0)
    assert not np.array_equal(new["image"], old["image"]) and new["source_stamp"] != old["source_stamp"]
    assert load_sample(ds.path(0))["source_stamp"] == new["source_stamp"]  # written back
    # a cache file without a fingerprint (older caches) is trusted as it is
    legacy = {**new, "source_stamp": None, "image": np.zeros_like(new["image"])}
    save_sample(ds.path(1), legacy)
    assert 1 not in ds.missing() and not ds.cached(1)["image"].any()
    # the files are hashed again only once they change: epochs of reads hash nothing
    import superfusion.export.data as data_module

    hashed = []
    monkeypatch.setattr(data_module, "source_stamp", lambda reader, token: hashed.append(token) or source_stamp(reader, token))
    fresh = MapDataset(root, "v1.0-mini", tokens, preset("tiny"), cache, None, seed=0)
    assert fresh.missing() == [] and hashed == [tokens[0]]  # (1 holds no stamp)
    for _ in range(3):
        fresh.cached(0)
    assert hashed == [tokens[0]]
