"""The package layout: old import paths re-export the moved names, one table of system names, the
checkpoint's image-rescale and detection-prior rules, and the two table layouts agree on the numbers."""
import numpy as np
import pytest

from mvpvnet import checkpoint as ckpt
from mvpvnet import systems
from mvpvnet.eval.scoring import Summary
from mvpvnet.eval.tables import average_row, object_table, summary_markdown, system_tables


def test_old_import_paths_re_export_the_moved_names():
    import mvpvnet
    import mvpvnet.data
    import mvpvnet.train.items as views
    import mvpvnet.eval as E
    import mvpvnet.eval.outputs as outputs
    import mvpvnet.eval.run as run
    import mvpvnet.evaluate as old_evaluate
    import mvpvnet.metrics as old_metrics
    import mvpvnet.published as old_published
    import mvpvnet.report as old_report
    import mvpvnet.train.trainer as old_train
    for name in old_metrics.__all__:
        assert getattr(old_metrics, name) is getattr(E, name), name
    for name in old_published.__all__ + old_report.__all__:
        assert getattr(old_published if name in old_published.__all__ else old_report, name) is getattr(E, name)
    for name in ("SampleOutcome", "IndexEvaluation", "EvaluationReport", "evaluate_indices", "evaluate_checkpoint",
                 "load_checkpoint"):
        assert getattr(old_evaluate, name) is getattr(run, name) is getattr(E, name), name
    assert old_evaluate.write_outputs is outputs.write_outputs and old_evaluate.bop_object_id("mug_0") == 7
    assert old_evaluate.system_label is systems.system_label and old_evaluate.SYSTEM_LABELS == systems.SYSTEM_LABELS
    assert old_evaluate.systems_for(1) == ("mono", "parallel") and old_evaluate.systems_for(2) == ("stereo",)
    for name in ("ViewSampleSet", "view_layout", "resize_views", "sample_views", "split_indices"):
        assert getattr(old_train, name) is getattr(views, name) is getattr(mvpvnet.data, name), name
    assert old_train.save_checkpoint_atomic is ckpt.save
    assert mvpvnet.evaluate_pose is E.evaluate_pose and mvpvnet.write_report is E.write_report


def test_system_table():
    from mvpvnet.predict.predictor import MODES
    assert systems.SYSTEMS == MODES == ("mono", "parallel", "stereo")
    assert [systems.system_label(m, b) for m, b in systems.THESIS_MODELS] == ["Mono", "Pr-18", "St-18", "St-34"]
    assert systems.system_label("mono", "resnet34") == "Mono-34" and systems.system_label("parallel", "resnet34") == "Pr-34"
    assert systems.system_name("parallel") == "Parallel-18" and systems.system_name("stereo", "resnet34") == "Stereo-34"
    assert systems.overlay_label("parallel") == "Pr-18" and systems.overlay_label("stereo") == "Stereo"
    assert systems.overlay_label(None) == systems.overlay_label("mono") == "multi-view"
    assert [systems.network_views(m) for m in systems.SYSTEMS] == [1, 1, 2]
    assert [systems.image_views(m) for m in systems.SYSTEMS] == [1, 2, 2]
    assert systems.MULTI_VIEW_SYSTEMS == ("parallel", "stereo")
    with pytest.raises(ValueError, match="mode must be mono, parallel or stereo"):
        systems.require_system("quad", "mode")


def test_dead_config_keys_are_gone():
    from mvpvnet.config import SCHEMA, ConfigError, apply_overrides, default_config
    assert "eval.modes" not in SCHEMA and "eval.diameter" not in SCHEMA
    with pytest.raises(ConfigError, match="eval.modes"):
        apply_overrides(default_config(), ["eval.modes=[mono]"])


def test_min_mask_pixels_and_image_scale_rules():
    assert ckpt.min_mask_pixels({"min_mask_pixels": 77}) == 77
    assert ckpt.min_mask_pixels({"min_mask_pixels": 0}) is None and ckpt.min_mask_pixels({}) is None
    assert ckpt.image_scale({}) == 1.0 and ckpt.image_scale({"image_scale": 0.5}) == 0.5
    assert ckpt.image_scale({"image_scale": 0.5}, 2.0) == 2.0
    r = ckpt.ImageRescale.of((48, 64, 3), 0.5)
    assert r.size == (24, 32) and r.factors == (0.5, 0.5)
    assert ckpt.ImageRescale.of((4, 6), 1.0).size == (4, 6) and ckpt.ImageRescale.of((4, 6), 0.5).size == (8, 8)
    uv = np.array([[10.0, 20.0], [0.0, 47.0]])
    assert np.allclose(r.stored_px(r.network_px(uv)), uv)
    img = np.zeros((48, 64, 3), np.uint8)
    assert r.image(img).shape == (24, 32, 3) and ckpt.ImageRescale.of(img.shape, 1.0).image(img) is img
    mask = np.zeros((24, 32), bool)
    assert r.stored_mask(mask).shape == (48, 64) and r.mask(np.zeros((48, 64), bool)).shape == (24, 32)


def _summary(auc, n_failed=0, right=0.9):
    return Summary(n=10, n_failed=n_failed, p2d=0.5, add_s=0.4, lt_2cm=0.3, cm5_deg5=0.2, mae_m=0.05, auc=auc,
                   mask_ap70_left=0.8, mask_ap70_right=right)


def test_both_table_layouts_share_rows_and_average():
    per = {3: _summary(0.5, n_failed=2), 1: _summary(float("nan"))}
    avg = average_row(per)
    assert avg["auc"] == 0.5 and avg["n"] == 20 and avg["n_failed"] == 2  # NaN rows left out, counts summed
    report = object_table("mug_0", "Pr-18", per)
    console = system_tables({"parallel": per}, "mug_0")
    for md in (report, console):
        rows = [ln for ln in md.splitlines() if ln.startswith("| T") or ln.startswith("| Average")]
        assert [r.split(" | ")[6] for r in rows] in (["-", "0.500", "0.500"], ["0.500", "-", "0.500"])
    assert console.splitlines()[0] == "Pr-18 on mug_0" and "| T3* |" in console and "| T1 |" in console
    assert "T3: 2 of 10" in console and "texture 3 had 2/10 failed samples (20.0%)" in report
    mono = system_tables({"mono": {1: _summary(0.5, right=None)}}, "mug_0")
    assert "| AP |" in mono and "APR" not in mono
    md = summary_markdown({"parallel": per}, "mug_0")
    assert "| Pr-18 (published) | 74.1 | 58 | 25.5 |" in md and "| Pr-18 (this run) | 50.0 | 30.0 | 50.0 |" in md


def test_old_format_summary_table_matches_the_new_tables():
    from mvpvnet.evaluate import format_summary_table
    from mvpvnet.eval.scoring import summary_values
    per = {1: _summary(0.5, n_failed=1), 2: _summary(0.7)}
    dicts = {"parallel": {**{t: summary_values(s) for t, s in per.items()}, "average": average_row(per)}}
    assert format_summary_table(dicts, "mug_0") == system_tables({"parallel": per}, "mug_0")
