import pytest

from mvpvnet.config import ConfigError, SCHEMA, apply_overrides, default_config, get, load_config, validate
from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_validate_and_cover_schema():
    cfg = default_config()
    assert validate(cfg) == cfg
    for key, (_, default, _) in SCHEMA.items():
        assert get(cfg, key) == default


def test_override_dotted_keys_and_types():
    cfg = apply_overrides(default_config(), ["train.lr=1e-4", "data.test_texture=all", "train.epochs=3",
                                             "augment.background_dir=null", "train.lr_milestones=[1, 2]"])
    assert cfg["train"]["lr"] == pytest.approx(1e-4)
    assert cfg["data"]["test_texture"] == "all"
    assert cfg["train"]["epochs"] == 3
    assert cfg["augment"]["background_dir"] is None
    assert cfg["train"]["lr_milestones"] == [1, 2]
    # an int given for a float key is accepted as float
    assert isinstance(apply_overrides(cfg, ["train.lr=1"])["train"]["lr"], float)


def test_unknown_key_is_named_and_valid_keys_listed():
    with pytest.raises(ConfigError) as err:
        apply_overrides(default_config(), ["train.lrate=0.1"])
    msg = str(err.value)
    assert "train.lrate" in msg and "train.lr" in msg and "data.object" in msg


def test_wrong_type_and_choice_name_the_key():
    with pytest.raises(ConfigError, match="train.epochs"):
        apply_overrides(default_config(), ["train.epochs=many"])
    with pytest.raises(ConfigError, match="system"):
        apply_overrides(default_config(), ["system=quad"])
    with pytest.raises(ConfigError, match="data.test_texture"):
        apply_overrides(default_config(), ["data.test_texture=some"])
    with pytest.raises(ConfigError, match="augment.scale_range"):
        apply_overrides(default_config(), ["augment.scale_range=[1.2, 0.8]"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(default_config(), ["train.epochs"])


def test_yaml_file_errors_name_file_and_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  epochs: 2\n  bogus: 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    assert "train.bogus" in str(err.value) and str(bad) in str(err.value)
    bad.write_text("train: 3\n")
    with pytest.raises(ConfigError, match="'train'"):
        load_config(bad)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.yaml")


@pytest.mark.parametrize("name", ["mono18", "parallel18", "stereo18", "stereo34", "demo"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIGS / f"{name}.yaml", ["data.root=/x"])
    assert cfg["data"]["root"] == "/x"
    if name != "demo":
        assert cfg["train"]["epochs"] == 150 and cfg["train"]["optimizer"] == "adam"
        assert cfg["augment"]["background_p"] == 0.5 and cfg["eval"]["priors"] is True
        assert cfg["augment"]["scale_range"] == [0.8, 1.2]
        # rotation only for the single-view networks (design.md)
        assert (cfg["augment"]["rotation_deg"] > 0) == (cfg["system"] in ("mono", "parallel"))
    assert (cfg["model"]["backbone"] == "resnet34") == (name == "stereo34")


def test_the_demo_refuses_a_system_it_does_not_train(capsys):
    from mvpvnet.demo import main
    assert main(["system=stereo", "data.root=/nonexistent/never/made"]) == 2
    err = capsys.readouterr().err
    assert "'system'" in err and "--system" in err and "stereo18" in err
    for argv, named in ((["--system", "stereo"], "--system"), (["--object", "cup_9"], "--object"),
                        (["--sytem", "mono"], "--sytem"), (["model.pretrained=x.pt"], "model.pretrained")):
        assert main(argv) == 2, argv
        assert named in capsys.readouterr().err


def test_the_demo_stages_of_each_system():
    from mvpvnet.demo import _stage_config, demo_stages
    (default,) = demo_stages([])
    cfg = _stage_config(default)
    assert (cfg["name"], cfg["system"], cfg["data"]["object"], cfg["data"]["root"]) == \
        ("demo", "parallel", "bottle_0", "data/demo")
    (mono,) = demo_stages(["train.max_steps=10"], "mono", "mug_0")
    cfg = _stage_config(mono)
    assert (cfg["system"], cfg["data"]["object"], cfg["synth"]["objects"], cfg["train"]["max_steps"]) == \
        ("mono", "mug_0", ["mug_0"], 10)
    assert cfg["data"]["root"] != "data/demo" and cfg["name"] != "demo"  # never the default run's files
    assert cfg["data"]["keypoints"] == "axis9" and _stage_config(default)["data"]["keypoints"] == "fps9"
    (own,) = demo_stages(["data.keypoints=fps9"], "parallel", "mug_0")
    assert _stage_config(own)["data"]["keypoints"] == "fps9"  # the user's choice wins
    (tod,) = demo_stages(["synth.scene=tod"])
    cfg = _stage_config(tod)
    assert cfg["synth"]["scene"] == "tod" and cfg["data"]["root"] == "data/demo_tod"  # never mixed with plain frames
    for system, backbone in (("stereo18", "resnet18"), ("stereo34", "resnet34")):
        views, pair = (_stage_config(s) for s in demo_stages(["train.max_steps=10"], system))
        assert (views["system"], pair["system"]) == ("parallel", "stereo")
        assert views["model"]["backbone"] == pair["model"]["backbone"] == backbone
        assert views["name"] != pair["name"] and pair["train"]["max_steps"] == 10  # the user's override wins
    views, pair = (_stage_config(s) for s in demo_stages(["name=mine"], "stereo18"))
    assert (views["name"], pair["name"]) == ("mine_views", "mine")  # a user's name, and still two run folders


def test_the_demo_reports_a_system_that_failed_every_frame(capsys, tmp_path):
    from unittest import mock
    import mvpvnet.demo as demo
    labels = {"mono": "Mono/cpu", "parallel": "Pr-18/cpu", "stereo": "St-18/cpu"}
    for mae, expected in (({"mono": float("nan"), "parallel": 0.0867}, "Mono/cpu -: every frame failed, Pr-18/cpu 86.7 mm"),
                          ({"mono": 0.04, "parallel": 0.01}, "(4.0x)"),
                          ({"stereo": float("nan")}, "St-18/cpu -: every frame failed")):
        res = demo.DemoResult("TABLE", mae, tmp_path, {"training_s": 1.0}, labels)
        with mock.patch.object(demo, "run_demo", return_value=res):
            assert demo.main(["--system", "stereo18" if "stereo" in mae else "parallel"]) == 0
        assert expected in capsys.readouterr().out
