"""Reports in the thesis layout and the published numbers beside them."""
import csv
import json

import numpy as np
import pytest

from mvpvnet.data.tod_objects import OBJECT_NAMES
from mvpvnet.eval.published import METHODS, PUBLISHED, published_value
from mvpvnet.eval.scoring import Summary
from mvpvnet.eval.tables import object_table, summary_rows, write_report


def summary(auc=0.8, lt=0.7, mae=0.02, n_failed=0, right=True, kp=False):
    return Summary(n=100, n_failed=n_failed, p2d=0.9, add_s=0.6, lt_2cm=lt, cm5_deg5=0.3, mae_m=mae, auc=auc,
                   mask_ap70_left=0.99, mask_ap70_right=0.95 if right else None,
                   kp_mae_m=0.01 if kp else None, kp_lt_2cm=0.9 if kp else None, kp_auc=0.88 if kp else None)


def test_published_transcription_is_consistent():
    assert set(PUBLISHED) == set(METHODS)
    for method, rows in PUBLISHED.items():
        for metric, vals in rows.items():
            objs = [vals[o] for o in OBJECT_NAMES]
            if vals["mean"] is None:
                continue
            # the printed mean column agrees with the printed per-object values (rounding)
            tol = 1.0 if metric == "MAE" and method == "Mono" else 0.15
            assert np.mean(objs) == pytest.approx(vals["mean"], abs=tol), (method, metric)
    assert published_value("KP", "MAE", "ball_0") == 3.8
    assert published_value("St-18", "AUC", "mug_2") is None
    assert published_value("St-34", "<2cm", "tree_0") == 57.3
    with pytest.raises(ValueError, match="method"):
        published_value("PVNet", "AUC", "ball_0")


def test_object_table_layout_and_failures():
    by_tex = {t: summary(auc=0.5 + 0.01 * t) for t in range(10)}
    by_tex[4] = summary(auc=0.54, n_failed=7)
    md = object_table("tree_0", "Stereo-34", by_tex)
    lines = md.splitlines()
    assert lines[2] == "| tree_0 | P2D | ADD(-S) | <2cm | MAE | 5c5d | AUC | APL | APR |"
    rows = [ln for ln in lines if ln.startswith("| T") or ln.startswith("| Average")]
    assert [r.split(" | ")[0][2:] for r in rows] == [f"T{t}" for t in range(4)] + ["T4*"] + \
        [f"T{t}" for t in range(5, 10)] + ["Average"]
    assert rows[-1].split(" | ")[6] == f"{np.mean([0.5 + 0.01 * t for t in range(10)]):.3f}"
    assert "texture 4 had 7/100 failed samples (7.0%)" in md
    mono = object_table("ball_0", "Mono-18", {0: summary(right=False)})
    assert "APR" not in mono and "Failed" not in mono


def test_write_report(tmp_path):
    results = {}
    for t in range(3):
        results[("mug_0", "Parallel-18", t)] = summary(auc=0.7 + 0.1 * t, mae=0.01 * (t + 1), kp=True)
        results[("ball_0", "Parallel-18", t)] = summary(auc=0.9, lt=0.5)
    paths = write_report(tmp_path / "rep", results)
    md = paths.markdown.read_text()
    assert "Parallel-18 results on ball_0" in md and "Parallel-18 results on mug_0" in md
    assert "| published | KP | AUC | 96.1 | 91.0 |" in md
    # ours: object value = average over textures, in percent / mm
    assert "| ours | Parallel-18 | AUC | 90.0 | 80.0 | 85.0 |" in md
    assert "| ours | Parallel-18 | MAE | 20.0 | 20.0 | 20.0 |" in md
    assert "| ours, KeyPose metrics | Parallel-18 | AUC | - | 88.0 |" in md
    with open(paths.results_csv) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and {r["object"] for r in rows} == {"mug_0", "ball_0"}
    assert float([r for r in rows if r["object"] == "mug_0" and r["texture"] == "2"][0]["mae_m"]) == 0.03
    doc = json.loads(paths.json.read_text())
    assert len(doc["results"]) == 6 and any(r["source"] == "published" for r in doc["summary"])
    with open(paths.summary_csv) as fh:
        srows = list(csv.DictReader(fh))
    assert {r["source"] for r in srows} == {"published", "ours", "ours, KeyPose metrics"}
    rows = summary_rows(results)
    pub_mean = [r for r in rows if r["method"] == "DF-O" and r["metric"] == "AUC"][0]["mean"]
    assert pub_mean == pytest.approx((90.0 + 67.8) / 2)  # mean over the objects shown
    with pytest.raises(ValueError, match="results"):
        write_report(tmp_path / "x", {})
