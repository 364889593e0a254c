"""Campaign outputs: records keep failures, the report has the paper's table, figures are written."""

from __future__ import annotations

import json

import numpy as np

from eyesurg.trials.report import TrialResult, figures, load_records, markdown_report, write_records


def _results():
    rng = np.random.default_rng(1)
    rs = []
    for i in range(4):
        rs.append(
            TrialResult(
                f"a{i}",
                "eye1",
                "autonomous",
                i,
                True,
                metrics={
                    "nav_2d_um": float(rng.normal(20, 5)),
                    "nav_depth_um": 5.0,
                    "nav_l2_um": 21.0,
                    "insertion_um": 25.0,
                    "insertion_depth_um": 6.0,
                    "rcm_mean_um": 4.0,
                    "total_s": 50.0,
                    "navigation_s": 30.0,
                    "insertion_s": 20.0,
                    "ade_um": 1.0,
                    "fde_um": 2.0,
                },
                trajectory={"tip_m": [[0, 0, 0], [1e-4, 0, -1e-4]]},
            )
        )
    rs.append(TrialResult("a4", "eye2", "autonomous", 4, False, failure="supervisor stop: STALE_BSCAN"))
    for i in range(3):
        rs.append(
            TrialResult(
                f"r{i}",
                "eye1",
                "robot-assisted",
                i,
                True,
                metrics={"nav_2d_um": float(rng.normal(60, 10)), "ade_um": 150.0, "fde_um": 200.0},
            )
        )
    return rs


def test_records_round_trip_and_keep_failures(tmp_path):
    rs = _results()
    write_records(rs, tmp_path)
    back = load_records(tmp_path / "trials.json")
    assert [r.trial_id for r in back] == [r.trial_id for r in rs]
    csv = (tmp_path / "trials.csv").read_text()
    assert "STALE_BSCAN" in csv and csv.count("\n") == len(rs) + 1


def test_report_has_paper_columns_and_ttest():
    md = markdown_report(_results(), "eyesurg trials --n 5")
    assert "| Needle insertion error (µm) | 25.0 ± 0.0 | 26.0 ± 12.0 |" in md
    assert "t-test" in md and "a4" in md and "STALE_BSCAN" in md


def test_figures_are_pngs(tmp_path):
    paths = figures(_results(), tmp_path)
    assert len(paths) == 4
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_combine_builds_one_report_from_campaign_folders(tmp_path):
    from eyesurg.trials.campaign import main
    from eyesurg.trials.report import TrialResult, write_records

    def res(mode, i, nav):
        return TrialResult(f"{mode[:4]}-{i}", "eye1", mode, i, True, metrics={"nav_2d_um": nav, "total_s": 30.0})

    a, b = tmp_path / "auto", tmp_path / "assist"
    write_records([res("autonomous", i, 15.0 + i) for i in range(4)], a)
    write_records([res("robot-assisted", i, 60.0 + 3 * i) for i in range(3)], b)
    (a / "report.md").write_text("# x\n\nCommand: `eyesurg trials --n 4`\n")
    out = tmp_path / "both"
    assert main(["--combine", str(a), str(b), "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert "Autonomous trials: 4" in md and "Robot-assisted trials: 3" in md and "t-test" in md
    assert "`eyesurg trials --n 4`" in md
    assert len(json.loads((out / "trials.json").read_text())) == 7 and (out / "metrics.png").is_file()


def test_combine_refuses_a_folder_without_records(tmp_path, capsys):
    import pytest

    from eyesurg.trials.campaign import main

    with pytest.raises(SystemExit) as e:
        main(["--combine", str(tmp_path / "nope"), "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "holds no trials.json" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_campaign_cycles_its_eyes_and_gives_each_trial_its_own_seed():
    from eyesurg.trials.report import trial_plan

    assert trial_plan(5, ["eye1", "eye2"], 7) == [("eye1", 7), ("eye2", 8), ("eye1", 9), ("eye2", 10), ("eye1", 11)]
