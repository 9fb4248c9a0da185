"""The ablation runner: statistics by hand, table assembly, and a tiny end-to-end run."""

import json
import math
import os

import pytest

from conftest import LEAN
from stereodiff_jax.cli import ablations

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_kendall_tau_hand_computed():
    # Same order, reversed order.
    assert ablations.kendall_tau([1, 2, 3, 4], [10, 20, 30, 40]) == 1.0
    assert ablations.kendall_tau([1, 2, 3, 4], [4, 3, 2, 1]) == -1.0
    # One swapped pair of 6: (5 - 1) / 6.
    assert ablations.kendall_tau([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6)
    # Ties (tau-b): a = [1, 1, 2], b = [1, 2, 3]: pairs (0,1) tie in a, (0,2) and (1,2)
    # concordant; tau_b = 2 / sqrt((3 - 1) (3 - 0)).
    assert ablations.kendall_tau([1, 1, 2], [1, 2, 3]) == pytest.approx(2 / math.sqrt(6))
    assert math.isnan(ablations.kendall_tau([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError, match="3 vs 2"):
        ablations.kendall_tau([1, 2, 3], [1, 2])


def test_aggregate_mean_and_spread():
    per_seed = [{"synthetic": {"all_epe": 1.0, "all_bad_3px": 10.0}},
                {"synthetic": {"all_epe": 2.0, "all_bad_3px": 14.0}}]
    mean, spread = ablations.aggregate(per_seed)
    assert mean == {"synthetic": {"all_epe": 1.5, "all_bad_3px": 12.0}}
    assert spread == {"synthetic": {"all_epe": 1.0, "all_bad_3px": 4.0}}


def test_tables_match_the_paper_and_share_the_full_row():
    # Every table ends with (or, for the pyramid, holds) the full model, and the full
    # model's paper numbers agree across the tables that report it.
    for name in ("sap", "attention", "refinement"):
        full = [r for r in ablations.TABLES[name][1] if r.overrides == ablations.FULL]
        assert len(full) == 1 and full[0].paper == (1.52, 0.51)
    assert [r.paper for r in ablations.TABLES["steps"][1]][2] == (1.52, 0.51)
    # The row id depends on overrides, seed, budget and resolved config, and is a valid
    # folder name.
    a = ablations.row_id((("model.scales", 1),), 0, 480)
    assert a == ablations.row_id((("model.scales", 1),), 0, 480)
    assert a != ablations.row_id((("model.scales", 1),), 1, 480)
    assert a != ablations.row_id((("model.scales", 2),), 0, 480)
    # an edited recipe (another resolved config) is another row
    assert a != ablations.row_id((("model.scales", 1),), 0, 480, '{"model": {"norm": "group"}}')
    assert "/" not in a and a.startswith("scales_1__seed0__steps480")


def test_build_table_orders_and_formats():
    rows = ablations.TABLES["pyramid"][1]
    # Fabricated scores: the same order as the paper for synthetic (tau = 1), reversed for
    # motorcycle (tau = -1); seed 1 adds 0.2 px, so the spread is 0.2 everywhere.
    results = {}
    for i, row in enumerate(rows):
        for s in (0, 1):
            e = 3.0 - i + 0.2 * s
            m = {"refined": {"all_epe": e, "all_bad_3px": e / 10, "edge_epe": e + 1,
                             "non_edge_epe": e - 0.5},
                 "initial": {"all_epe": 9.0}}
            mo = dict(m, refined=dict(m["refined"], all_epe=1.0 + i))
            results[(row.overrides, s)] = {"by_steps": {"4": {"synthetic": m, "motorcycle": mo}}}
    t = ablations.build_table("pyramid", rows, results, [0, 1], 4,
                              {"synthetic": {"all_epe": 2.5, "all_bad_3px": 0.2}})
    assert [r["ours"]["synthetic"]["all_epe"] for r in t["rows"]] == pytest.approx([3.1, 2.1, 1.1])
    assert all(r["spread"]["synthetic"]["all_epe"] == pytest.approx(0.2) for r in t["rows"])
    assert t["kendall_tau"]["synthetic_epe_vs_sceneflow_epe"] == pytest.approx(1.0)
    assert t["kendall_tau"]["motorcycle_epe_vs_sceneflow_epe"] == pytest.approx(-1.0)
    # initial 9.0 everywhere: the gain grows down the table as the paper's EPE falls
    assert t["kendall_tau"]["synthetic_gain_vs_sceneflow_epe"] == pytest.approx(1.0)
    md = ablations.table_markdown(t, "configs/small.py", 480)
    assert ("| Large (H/4) | 3.10 | 31.0 | 1.00 | 31.0 | 0.20 / 0.00 | 5.90 / 8.00 | 2.03 | 1.30 |"
            in md)
    assert t["rows"][0]["gain"]["synthetic"]["all_epe"] == pytest.approx(9.0 - 3.1)
    assert "OpenCV SGBM (reference) | 2.50 | 20.0" in md  # bad-3 fractions shown in %


def test_runner_tiny_budget_writes_tables_and_skips_finished_rows(tmp_path, capsys):
    out = tmp_path / "abl"
    argv = ["--table", "refinement", "--recipe", os.path.join(REPO, "configs", "smoke.py"),
            "--out", str(out), "--seeds", "0", "--train_steps", "2",
            "--only", "none",  # one trained row; build_table's ordering of many is tested above
            "--datasets", "synthetic", "--eval_pairs", "1", "--set", "train.batch_size=2"]
    argv += [x for k, v in LEAN.items() for x in ("--set", f"model.{k}={v}")]  # conftest.py
    tables = ablations.main(argv)
    t = tables["refinement"]
    assert t["partial"] and [r["name"] for r in t["rows"]] == ["Initial disparity, no refinement"]
    for ext in ("json", "md", "png"):
        assert (out / f"table_refinement.{ext}").stat().st_size > 0
    with open(out / "table_refinement.json") as f:
        saved = json.load(f)
    assert saved["rows"][0]["paper"] == {"kitti2015_3px": 1.95, "sceneflow_epe": 1.25}
    assert math.isfinite(saved["rows"][0]["ours"]["synthetic"]["all_epe"])
    assert "synthetic" in saved["sgbm"]
    rows = sorted(os.listdir(out / "rows"))
    assert len(rows) == 1 and all("steps2" in r for r in rows)
    capsys.readouterr()
    again = ablations.main(argv)
    log = capsys.readouterr().out
    assert log.count("done, skipped") == 1
    assert again["refinement"]["rows"] == t["rows"]


def test_overrides_parse_literals_and_refuse_unknown_fields():
    from stereodiff_jax.config import apply_overrides, load_config, parse_overrides

    ov = parse_overrides(["model.scales=2", "data.synthetic_hw=(64,128)", "model.attention=se",
                          "train.learning_rate=1e-3", "model.use_ssb=False"])
    assert ov == (("model.scales", 2), ("data.synthetic_hw", (64, 128)),
                  ("model.attention", "se"), ("train.learning_rate", 1e-3),
                  ("model.use_ssb", False))
    config = load_config(os.path.join(REPO, "configs", "smoke.py"))
    apply_overrides(config, ov)
    assert config.model.scales == 2 and tuple(config.data.synthetic_hw) == (64, 128)
    with pytest.raises(KeyError, match="model.scale: the config has no such field"):
        apply_overrides(config, parse_overrides(["model.scale=2"]))
    with pytest.raises(ValueError, match="not FIELD=VALUE"):
        parse_overrides(["model.scales"])
