"""`superfusion benchmark`: the definitions, building their worlds, the train commands and
where each definition's report goes."""
import json
from pathlib import Path

import pytest

from superfusion.cli.main import build_parser, main
from superfusion.jobs.benchmark import build, load_definition, results_paths, train_argv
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
    # a study's factor: more train flags after the recipe's, a repeated flag taking its later value
    argv = train_argv(d, "R", "RUNS", "camera_only", 0, extra=["--camera-trunk", "efficientnet-lite0",
                                                               "--dataroot", "other/trainval"])
    args = build_parser().parse_args(argv)
    assert args.camera_trunk == "efficientnet-lite0" and args.dataroot == "other/trainval"
    # the recipe's horizon blur reaches every arm's train command; none without it
    assert args.horizon_blur is None
    blurred = {**d, "recipe": {**d["recipe"], "horizon_blur": 6}}
    assert build_parser().parse_args(train_argv(blurred, "R", "RUNS", "superfusion", 0)).horizon_blur == 6
    # and so does its image crop
    assert args.image_crop is None
    cropped = {**d, "recipe": {**d["recipe"], "image_crop": [0.5, 0.75], "white_balance": 0.15}}
    args = build_parser().parse_args(train_argv(cropped, "R", "RUNS", "camera_only", 0))
    assert args.image_crop == [0.5, 0.75] and args.white_balance == 0.15


def test_build_simulates_once_and_names_bad_worlds(tmp_path, capsys):
    d = {"name": "t", "worlds": {"w": {"seed": 3, "scenes": 1, "samples": 1, "args": ["--sweeps", "1"]}},
         "splits": {}, "recipe": {}, "arms": {}}
    assert build(d, tmp_path, workers=1, log=lambda s: None, progress=False) == ["w"]
    assert "simulate" not in capsys.readouterr().err  # --no-progress silences the simulator's bar
    assert (tmp_path / "w" / "v1.0-mini" / "sample.json").is_file()
    stamp = json.loads((tmp_path / "w" / "benchmark-world.json").read_text())
    assert stamp["seed"] == 3 and stamp["benchmark"] == "t"
    assert build(d, tmp_path, workers=1, log=lambda s: None) == []  # up to date
    # another definition with the same world parameters reuses the world
    assert build({**d, "name": "t2"}, tmp_path, workers=1, log=lambda s: None) == []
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


REPO = Path(__file__).resolve().parents[1]


def test_sim_v3_is_sim_v2_on_physics_11_in_fp32():
    """sim-v3 pins physics 11, the default when it was defined; new datasets have moved on
    (physics 13) and the benchmark rebuilds as it was."""
    v2, v3 = (load_definition(REPO / "benchmarks" / f"sim-v{k}.json") for k in (2, 3))
    from superfusion.datasets.sim.physics import PHYSICS, PHYSICS_MODELS

    assert {w["physics"] for w in v3["worlds"].values()} == {11} and 11 in PHYSICS_MODELS and PHYSICS > 11
    assert {w["physics"] for w in v2["worlds"].values()} == {2}  # sim-v2 stays as it was
    # same worlds (seeds, sizes, stress flags), splits, arms and recipe but for the precision
    strip = lambda ws: {k: {**w, "physics": None} for k, w in ws.items()}  # noqa: E731
    assert strip(v2["worlds"]) == strip(v3["worlds"])
    assert v2["splits"] == v3["splits"] and v2["arms"] == v3["arms"]
    assert {**v2["recipe"], "precision": None, "note": None} == {**v3["recipe"], "precision": None, "note": None}
    assert v3["recipe"]["precision"] == "fp32"
    test_seed = v3["worlds"][v3["splits"]["test"]["world"]]["seed"]
    assert test_seed != v3["worlds"][v3["splits"]["train"]["world"]]["seed"]  # the held-out world


def test_sim_v4_is_sim_v3_with_the_chosen_physics_and_camera_trunk():
    """sim-v4 is sim-v3 with what the factor study chose: physics 13 worlds and the ImageNet
    camera trunk in the recipe, so every arm's train command carries it; sim-v3's own test
    world is one of its worlds, bit for bit, so the two benchmarks compare."""
    v3, v4 = (load_definition(REPO / "benchmarks" / f"sim-v{k}.json") for k in (3, 4))
    extra = v4["worlds"].pop("test_physics11")
    assert extra == v3["worlds"]["test"]  # seed, size and physics 11
    assert {w["physics"] for w in v4["worlds"].values()} == {13}
    strip = lambda ws: {k: {**w, "physics": None} for k, w in ws.items()}  # noqa: E731
    assert strip(v3["worlds"]) == strip(v4["worlds"])
    assert v4["splits"].pop("test_physics11") == {"world": "test_physics11"}
    assert v3["splits"] == v4["splits"] and v3["arms"] == v4["arms"]
    assert {k: v for k, v in v4["recipe"].items() if k not in ("note", "camera_trunk")} == \
        {k: v for k, v in v3["recipe"].items() if k != "note"}
    assert results_paths(v4)[1] not in (results_paths(v3)[1], Path("docs/results"))  # the runs never mix
    for variant in ("superfusion", "lidar_only"):
        args = build_parser().parse_args(train_argv(v4, "R", "RUNS", variant, 0))
        assert args.camera_trunk == "efficientnet-lite0"
    args = build_parser().parse_args(train_argv(v3, "R", "RUNS", "superfusion", 0))
    assert args.camera_trunk is None  # sim-v3's recipe: the preset's trunk


def test_sim_v5_is_sim_v4_with_the_horizon_blur():
    """sim-v5 is sim-v4 with the recipe's horizon blur: the same worlds (so one data root
    serves both), splits, arms and seeds, every arm's train command carrying the blur, and
    its own results files."""
    v4, v5 = (load_definition(REPO / "benchmarks" / f"sim-v{k}.json") for k in (4, 5))
    assert v4["worlds"] == v5["worlds"] and v4["splits"] == v5["splits"] and v4["arms"] == v5["arms"]
    assert v5["recipe"]["horizon_blur"] == 6
    assert {k: v for k, v in v5["recipe"].items() if k not in ("note", "horizon_blur")} == \
        {k: v for k, v in v4["recipe"].items() if k != "note"}
    assert results_paths(v5)[1] != results_paths(v4)[1]
    for variant in ("superfusion", "camera_only", "bevfusion"):
        args = build_parser().parse_args(train_argv(v5, "R", "RUNS", variant, 1))
        assert args.horizon_blur == 6 and args.camera_trunk == "efficientnet-lite0"
    assert build_parser().parse_args(train_argv(v4, "R", "RUNS", "superfusion", 1)).horizon_blur is None


def test_each_definition_reports_into_its_own_files(tmp_path):
    v2, v3 = (load_definition(REPO / "benchmarks" / f"sim-v{k}.json") for k in (2, 3))
    assert results_paths(v2) == (Path("docs/results.md"), Path("docs/results"))
    md3, folder3 = results_paths(v3)
    assert md3 != Path("docs/results.md") and folder3 != Path("docs/results")
    assert results_paths(v2, tmp_path / "r.md") == (tmp_path / "r.md", tmp_path / "results")
    assert results_paths(v3, tmp_path / "r.md") == (tmp_path / "r.md", folder3)  # the runs never mix
    assert json.loads((REPO / "docs" / "results" / "runs.json").read_text())["worlds"]  # sim-v2's records stay
