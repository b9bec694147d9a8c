"""The paper's tables on the benchmark: seeds aggregated with their spread, the claims
judged on the seed ranges, and `superfusion benchmark score / report` end to end."""
import json

import pytest

from superfusion.evaluation.fidelity import NOT_REPRODUCED, PAPER, REPRODUCED, UNRESOLVED, compare, fidelity, markdown

INTERVALS = ("0-30", "30-60", "60-90", "all")


def fake_results(mean_iou: dict, no_camera: float = 0.8, planning: float = 0.5) -> dict:
    """A results.json with network IoU `mean_iou` {interval: fraction} for every class."""
    def cells(scale=1.0):
        row = {k: v * scale for k, v in mean_iou.items()}
        return {c: dict(row) for c in ("divider", "ped_crossing", "boundary", "mean")}
    return {"iou": cells(0.5), "ap": {"superfusion": cells(0.4), "superfusion-public": cells(0.45)},
            "planning": {"success_rate": planning, "success_rate_map_dependent": planning / 2},
            "modality": {"both": cells(), "no_camera": cells(no_camera), "no_lidar": cells(0.3)}}


def flat(x):
    return {k: x for k in INTERVALS}


def test_seeds_are_averaged_with_their_range_and_claims_follow_the_ranges():
    t1 = {"superfusion": {"0": fake_results(flat(0.30), planning=0.8), "1": fake_results(flat(0.34), planning=0.9)},
          "bevfusion": {"0": fake_results(flat(0.20), planning=0.5), "1": fake_results(flat(0.22), planning=0.6)},
          "lidar_only": {"0": fake_results(flat(0.31)), "1": fake_results(flat(0.33))}}
    t4 = {"no_cross_attention": {"0": fake_results(flat(0.25)), "1": fake_results(flat(0.26))},
          "no_depth_prior": {"0": fake_results(flat(0.36)), "1": fake_results(flat(0.40))}}
    f = fidelity(t1, t4, benchmark="benchmarks/x.json @ abc")
    sf = f["table1"]["superfusion"]
    assert sf["seeds"] == [0, 1]
    assert sf["iou"]["mean"]["60-90"] == pytest.approx(32.0) and sf["iou_spread"]["mean"]["60-90"] == [30.0, 34.0]
    assert sf["vector_iou"]["divider"]["all"] == pytest.approx(16.0) and sf["ap_public"]["mean"]["0-30"] == pytest.approx(14.4)
    assert f["table6"]["superfusion"]["planning"] == pytest.approx(85.0)
    assert f["modality"]["superfusion"]["drop_without_camera"]["60-90"] == pytest.approx(20.0)
    verdicts = {c["claim"]: c["verdict"] for c in f["claims"]}
    # SF 30-34 vs LiDAR-only 31-33: the ranges overlap -> unresolved
    assert verdicts["SuperFusion has the best mean IoU at 60-90 m"] == UNRESOLVED
    assert verdicts["bevfusion beats lidar_only in mean IoU overall"] == NOT_REPRODUCED
    assert verdicts["removing cross attention lowers the mean IoU (no_cross_attention below the full model)"] == REPRODUCED
    assert verdicts["removing depth prior lowers the mean IoU (no_depth_prior below the full model)"] == NOT_REPRODUCED
    assert verdicts["planning success: superfusion above bevfusion (paper: 72 % vs 49 %)"] == REPRODUCED
    md = markdown(f)
    assert "| superfusion | 2 | 32.0 (30.0-34.0) |" in md
    assert "*paper: SuperFusion*" in md and f"*{PAPER['table1_iou']['superfusion']['mean']['60-90']:.1f}*" in md
    assert "not resolvable at this noise" in md
    json.dumps(f)  # the fidelity file is plain JSON


def test_module_alternatives_table_and_claims():
    t1 = {"superfusion": {"0": fake_results(flat(0.30)), "1": fake_results(flat(0.31))}}
    t5 = {"align_conv": {"0": fake_results(flat(0.20)), "1": fake_results(flat(0.21))},
          "depth_channel_bin": {"0": fake_results(flat(0.305)), "1": fake_results(flat(0.31))}}
    f = fidelity(t1, {}, benchmark="b", table5_runs=t5)
    assert set(f["table5"]) == {"align_conv", "depth_channel_bin", "superfusion"}  # the full model as the reference row
    assert f["table5"]["align_conv"]["iou"]["mean"]["all"] == pytest.approx(20.5)
    verdicts = {c["claim"]: c["verdict"] for c in f["claims"]}
    assert verdicts["BEVAlign beats ConvAlign (BEVFusion-MIT) in mean IoU (align_conv below the full model)"] == REPRODUCED
    assert verdicts["the depth channel with raw depths beats depth channel (bin) in mean IoU "
                    "(depth_channel_bin below the full model)"] == UNRESOLVED
    md = markdown(f)
    assert "### Table V" in md and "| align_conv (ConvAlign (BEVFusion-MIT)) | 2 | 20.5 (20.0-21.0) |" in md
    assert f"*{PAPER['table5_iou']['depth_encoder']['mean']:.1f}*" in md
    assert "### Table V:" not in markdown(fidelity(t1, {}, benchmark="b"))  # no runs, no table


def test_a_carried_aggregate_merges_with_new_seeds_like_the_seeds_themselves():
    """An arm whose per-seed numbers are gone (only its aggregate of seeds 0-1 survives)
    merges with a new seed 2 into the same entry as the three seeds' own results."""
    from superfusion.evaluation.fidelity import merge_records, run_numbers, variant_entry

    res = {"0": fake_results(flat(0.30), planning=0.8), "1": fake_results(flat(0.3411), planning=0.9),
           "2": fake_results(flat(0.25), planning=0.7)}
    carried = {"seeds": [0, 1], "entry": variant_entry({k: res[k] for k in ("0", "1")})}
    merged = merge_records([{"seeds": [2], "numbers": run_numbers(res["2"])}, carried])
    direct = variant_entry(res)
    assert merged["seeds"] == [0, 1, 2] == direct["seeds"]
    assert merged["iou_spread"] == direct["iou_spread"] and merged["planning_spread"] == direct["planning_spread"]
    for key in ("iou", "ap", "vector_iou", "iou_no_lidar"):
        for c, row in direct[key].items():
            for k, v in row.items():  # the aggregate's mean is rounded to 0.01
                assert merged[key][c][k] == pytest.approx(v, abs=0.01)
    assert merged["planning"] == pytest.approx(direct["planning"], abs=0.01)
    assert merge_records([carried]) == carried["entry"]
    with pytest.raises(ValueError, match="repeat"):
        merge_records([carried, {"seeds": [1], "numbers": run_numbers(res["1"])}])


def test_compare_margin_and_missing_sides():
    assert compare((10.5, 12), (3, 4), margin=6) == REPRODUCED
    assert compare((10, 12), (5, 6), margin=6) == UNRESOLVED
    assert compare((10, 11), (5, 6), margin=6) == NOT_REPRODUCED
    assert compare(None, (1, 2)) is None
    assert compare((50, 50, 1), (10, 10, 1)) == UNRESOLVED  # one seed a side says nothing about the noise
    assert compare((50, 52, 2), (10, 11, 2)) == REPRODUCED


def test_a_gap_within_the_seed_noise_is_not_resolvable():
    from superfusion.evaluation.fidelity import seed_noise

    # two seeds of one arm with the same score (a zero range) and 0.4 points between the arms:
    # the ranges do not overlap, but the other arms' seeds differ by 2 points
    sf, bev = (85.4, 86.0, 2, 85.7), (85.3, 85.3, 2, 85.3)
    noise = seed_noise([sf, bev, (55.7, 64.2, 2, 59.9), (86.9, 87.2, 2, 87.1), (83.3, 83.3, 1, 83.3)])
    assert noise == pytest.approx((0.6 + 0.0 + 8.5 + 0.3) / 4)  # the one-seed arm does not count
    assert compare(sf, bev) == REPRODUCED  # ranges alone
    assert compare(sf, bev, noise=noise) == UNRESOLVED
    assert compare((60, 61, 2, 60.5), (10, 11, 2, 10.5), noise=noise) == REPRODUCED
    assert compare((10, 11, 2, 10.5), (60, 61, 2, 60.5), noise=noise) == NOT_REPRODUCED
    assert compare((10, 11, 2, 10.5), (10.8, 12, 2, 11.4), noise=noise) == UNRESOLVED  # below, within noise
    assert seed_noise([None, (1, 1, 1, 1)]) == 0.0


def test_paper_numbers_are_the_published_ones():
    assert PAPER["table1_iou"]["superfusion"]["divider"]["60-90"] == 29.2
    assert PAPER["table1_iou"]["lidar_only"]["mean"]["60-90"] == pytest.approx((4.4 + 1.7 + 6.2) / 3, abs=0.01)
    assert PAPER["table1_ap"]["bevfusion"]["boundary"]["all"] == 42.8
    assert PAPER["table4_iou"]["no_depth_supervision"]["divider"] == 25.4
    assert PAPER["table6"] == {"hdmapnet_fusion": 45.0, "bevfusion": 49.0, "superfusion": 72.0}


def test_score_and_report_end_to_end(tmp_path, sim_small, capfd):
    """A finished (tiny) run is exported, maps the test world and is evaluated; the report
    rewrites only the part of results.md between its markers."""
    import shutil

    import torch

    from superfusion.export.model import build_model
    from superfusion.jobs.benchmark import TABLES_BEGIN, TABLES_END, report, score
    from superfusion.runtime.config import preset
    from superfusion.runtime.errors import InputError

    root = tmp_path / "worlds"
    shutil.copytree(sim_small, root / "test")
    d = {"name": "t", "_path": "benchmarks/t.json", "recipe": {"epochs": 1},
         "splits": {"test": {"world": "test"}}, "arms": {"table1": ["superfusion"], "table4": [], "seeds": [0]}}
    runs = tmp_path / "runs"
    run = runs / "superfusion-s0"
    run.mkdir(parents=True)
    with pytest.raises(InputError, match="finished run"):
        score(d, root, runs, "superfusion", 0, log=lambda *a: None)
    torch.manual_seed(0)
    cfg = preset("tiny")
    torch.save({"config": cfg.to_json(), "model": build_model(cfg).state_dict()}, run / "checkpoint.pt")
    (run / "val_epoch_1.json").write_text("{}")
    logs: list[str] = []
    capfd.readouterr()
    res = score(d, root, runs, "superfusion", 0, log=logs.append, progress=False)
    err = capfd.readouterr().err
    assert "evaluate:" not in err and "modality check:" not in err  # benchmark score --no-progress
    # scored on onnxruntime whatever `auto` would find on this machine
    assert [m for m in logs if m.startswith("predict: inference on")] == ["predict: inference on ort"]
    r = json.loads(res.read_text())
    assert r["frames"] == 6 and set(r["modality"]) >= {"both", "no_camera", "no_lidar"}
    mtime = res.stat().st_mtime
    assert score(d, root, runs, "superfusion", 0, log=lambda *a: None) == res and res.stat().st_mtime == mtime
    md = tmp_path / "docs" / "results.md"
    md.parent.mkdir()
    md.write_text(f"# Results\n\nprose before\n\n{TABLES_BEGIN}\nold tables\n{TABLES_END}\n\nprose after\n")
    f = report(d, runs, md, log=lambda *a: None)
    text = md.read_text()
    assert "prose before" in text and "prose after" in text and "old tables" not in text
    assert "### Table I" in text and "| superfusion | 1 |" in text
    saved = json.loads((md.parent / "results" / "fidelity.json").read_text())
    assert saved["table1"]["superfusion"]["seeds"] == [0] and saved == json.loads(json.dumps(f, sort_keys=True))
    assert saved["benchmark"].startswith("benchmarks/t.json @ ")
    shutil.copytree(run, tmp_path / "saved-run")

    # a stress world: the full model and the ablation that world stresses, the test world's
    # export reused; the report gives it a table and a claim of its own
    shutil.copytree(sim_small, root / "stress_calibration")
    d["worlds"] = {"test": {}, "stress_calibration": {}}
    d["arms"]["table4"] = ["no_bev_alignment"]
    abl = runs / "no_bev_alignment-s0"
    shutil.copytree(run, abl, ignore=shutil.ignore_patterns("test"))
    with pytest.raises(InputError, match="built world"):
        score(d, root, runs, "superfusion", 0, log=lambda *a: None, world="stress_calibration")
    (root / "stress_calibration" / "benchmark-world.json").write_text("{}")
    with pytest.raises(InputError, match="--world"):
        score(d, root, runs, "superfusion", 0, log=lambda *a: None, world="nowhere")
    for r_ in (run, abl):
        res = score(d, root, runs, r_.name.split("-s")[0], 0, log=lambda *a: None, world="stress_calibration")
        assert res == r_ / "stress_calibration" / "eval" / "results.json" and res.is_file()
    assert not (run / "stress_calibration" / "model.onnx").exists()  # the test world's export, reused
    f = report(d, runs, md, log=lambda *a: None)
    text = md.read_text()
    assert "### Stress world `stress_calibration`" in text and "(+ 2 on stress worlds)" in text
    assert set(f["stress"]["stress_calibration"]) == {"superfusion", "no_bev_alignment"}
    claim = [c for c in f["claims"] if "stress_calibration" in c["claim"]]
    assert len(claim) == 1 and claim[0]["verdict"] == UNRESOLVED  # one seed a side

    # the runs' numbers are kept beside the tables: with the runs gone (a lost machine) the
    # report gives the same tables; a run scored again replaces its seed's record, and one
    # inside a carried aggregate is checked against it
    store = md.parent / "results" / "runs.json"
    kept = json.loads(store.read_text())
    assert set(kept["worlds"]) == {"test", "stress_calibration"}
    assert kept["worlds"]["test"]["superfusion"][0]["seeds"] == [0]
    shutil.rmtree(runs)
    runs.mkdir()
    assert report(d, runs, md, log=lambda *a: None) == f and md.read_text() == text
    entry = f["table1"]["superfusion"]
    kept["worlds"]["test"]["superfusion"] = [{"seeds": [0, 1], "entry": {**entry, "seeds": [0, 1]}, "source": "s"}]
    store.write_text(json.dumps(kept))
    shutil.copytree(tmp_path / "saved-run", runs / "superfusion-s0")
    logs: list[str] = []
    f2 = report(d, runs, md, log=logs.append)
    assert f2["table1"]["superfusion"]["seeds"] == [0, 1]  # the aggregate stays; the run checks it
    assert any("checked against the carried aggregate of seeds [0, 1]" in m for m in logs)


def test_stress_claims_follow_the_seed_ranges():
    from superfusion.evaluation.fidelity import stress_claims, variant_entry

    def arm(*levels):
        return variant_entry({str(i): fake_results(flat(x)) for i, x in enumerate(levels)})

    stress = {"stress_calibration": {"superfusion": arm(0.40, 0.41), "no_bev_alignment": arm(0.30, 0.31)},
              "stress_dusk": {"superfusion": arm(0.30, 0.31), "no_depth_prior": arm(0.40, 0.41)},
              "elsewhere": {"superfusion": arm(0.3, 0.3)}}
    verdicts = {c["claim"].split("(")[1].split(")")[0]: c["verdict"] for c in stress_claims(stress)}
    assert verdicts == {"stress_calibration": REPRODUCED, "stress_dusk": NOT_REPRODUCED}


def test_store_records_adds_replaces_and_checks_runs(tmp_path):
    """The records the report keeps: a new seed is added, a seed recorded on its own is
    replaced by its run (the log says how far its numbers moved), a seed inside a carried
    aggregate stays there and its run is checked against the aggregate's range."""
    from superfusion.evaluation.fidelity import run_numbers, variant_entry
    from superfusion.jobs.benchmark import store_records

    d = {"splits": {"test": {"world": "test"}}, "worlds": {"test": {}},
         "arms": {"table1": ["superfusion", "lidar_only", "bevfusion"], "table4": [], "seeds": [0, 1]}}
    runs = tmp_path / "runs"
    fresh = {("superfusion", 0): fake_results(flat(0.30)), ("superfusion", 1): fake_results(flat(0.32)),
             ("lidar_only", 0): fake_results(flat(0.28)), ("bevfusion", 0): fake_results(flat(0.21)),
             ("superfusion", 2): fake_results(flat(0.31))}  # a seed beyond the definition's counts too
    for (v, s), r in fresh.items():
        p = runs / f"{v}-s{s}" / "test" / "eval" / "results.json"
        p.parent.mkdir(parents=True)
        p.write_text(json.dumps(r))
    kept = {"test": {"superfusion": [{"seeds": [0], "numbers": run_numbers(fake_results(flat(0.29))), "source": "old"}],
                     "bevfusion": [{"seeds": [0], "source": "carried", "entry": variant_entry(
                         {"0": fake_results(flat(0.2))})}],
                     "lidar_only": [{"seeds": [0, 1], "source": "carried",
                                     "entry": variant_entry({"0": fake_results(flat(0.28)),
                                                             "1": fake_results(flat(0.26))})}]}}
    logs: list[str] = []
    out = store_records(d, runs, kept, log=logs.append)
    sf = {r["seeds"][0]: r for r in out["test"]["superfusion"]}
    assert set(sf) == {0, 1, 2} and sf[0]["numbers"] == run_numbers(fresh[("superfusion", 0)])
    assert sf[0]["source"].endswith(", scored " + sf[0]["source"].rsplit(" ", 1)[1])
    assert any("superfusion-s0 on test replaces its record; numbers moved by up to 1.00 points" in m for m in logs)
    assert out["test"]["lidar_only"] == kept["test"]["lidar_only"]  # the aggregate stays
    # a one-seed aggregate is that seed's record: the run replaces it
    assert out["test"]["bevfusion"] == [{"seeds": [0], "numbers": run_numbers(fresh[("bevfusion", 0)]),
                                         "source": out["test"]["bevfusion"][0]["source"]}]
    assert any("bevfusion-s0 on test replaces its record; numbers moved by up to" in m for m in logs)
    check = [m for m in logs if "lidar_only-s0" in m]
    assert len(check) == 1 and "seeds [0, 1]" in check[0]
    n, total = (int(x) for x in check[0].split(": ")[-1].split(" cells")[0].split(" of "))
    assert n == total > 0  # the run is one end of the aggregate's range in every cell
    assert kept["test"]["superfusion"][0]["source"] == "old"  # the input is not modified
    (runs / "superfusion-s2b").mkdir()  # not a seed's folder
    assert {r["seeds"][0] for r in store_records(d, runs, {})["test"]["superfusion"]} == {0, 1, 2}
