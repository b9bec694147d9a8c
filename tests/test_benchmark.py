"""`superfusion benchmark`: the definition, building its worlds, and the train commands."""
import json

import pytest

from superfusion.cli.benchmark import build, load_definition, train_argv
from superfusion.cli.main import build_parser, main
from superfusion.runtime.errors import InputError


def test_the_repository_definition_is_complete_and_keeps_test_apart():
    d = load_definition()
    assert d["name"] == "sim-v2"  # the study benchmark, on the realistic simulator (physics 2)
    seeds = {name: w["seed"] for name, w in d["worlds"].items()}
    assert len(set(seeds.values())) == len(seeds)  # every world its own seed, so its own roads
    test = d["worlds"]["test"]
    assert test["scenes"] >= 6 and test["samples"] >= 30
    train, val = set(d["splits"]["train"]["scenes"]), set(d["splits"]["val"]["scenes"])
    assert len(train) >= 20 and val and not train & val
    assert d["splits"]["test"]["world"] == "test" and d["splits"]["train"]["world"] != "test"
    assert len(d["arms"]["seeds"]) >= 2 and "superfusion" in d["arms"]["table1"]
    argv = train_argv(d, "R", "RUNS", "lidar_only", 1, time_limit_min=30, resume=True)
    args = build_parser().parse_args(argv)  # the train command accepts every flag
    assert args.preset == d["recipe"]["preset"] and args.variant == "lidar_only" and args.seed == 1
    assert args.out.endswith("lidar_only-s1") and args.resume and args.time_limit_min == 30
    assert args.train_scenes == d["splits"]["train"]["scenes"]


def test_build_simulates_once_and_names_bad_worlds(tmp_path, capsys):
    d = {"name": "t", "worlds": {"w": {"seed": 3, "scenes": 1, "samples": 1, "args": ["--sweeps", "1"]}},
         "splits": {}, "recipe": {}, "arms": {}}
    assert build(d, tmp_path, workers=1, log=lambda s: None, progress=False) == ["w"]
    assert "simulate" not in capsys.readouterr().err  # --no-progress silences the simulator's bar
    assert (tmp_path / "w" / "v1.0-mini" / "sample.json").is_file()
    stamp = json.loads((tmp_path / "w" / "benchmark-world.json").read_text())
    assert stamp["seed"] == 3 and stamp["benchmark"] == "t"
    assert build(d, tmp_path, workers=1, log=lambda s: None) == []  # up to date
    with pytest.raises(InputError, match="--worlds"):
        build(d, tmp_path, ["nope"], log=lambda s: None)
    d["worlds"]["w"]["args"] = ["--fog", "1"]
    d["worlds"]["w"]["seed"] = 4
    with pytest.raises(InputError, match="world args"):
        build(d, tmp_path, log=lambda s: None)


def test_worlds_pin_a_physics_version_that_exists(tmp_path):
    from superfusion.datasets.sim.simulate import PHYSICS_VERSIONS, simulate

    d = load_definition()
    assert all(w.get("physics") in PHYSICS_VERSIONS for w in d["worlds"].values())
    with pytest.raises(InputError, match="physics"):
        simulate(tmp_path, n_scenes=1, n_samples=1, physics=99, progress=False)


def test_commands_lists_every_arm_and_seed(capsys):
    assert main(["benchmark", "commands", "--root", "B", "--runs", "R"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    d = load_definition()
    n_arms = sum(len(d["arms"].get(t, [])) for t in ("table1", "table4", "table5"))
    assert n_arms == 15 and len(lines) == n_arms * len(d["arms"]["seeds"])
    assert any("--variant depth_encoder_bin" in line for line in lines)
    assert all(line.startswith("superfusion train --preset long") for line in lines)
