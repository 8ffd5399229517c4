"""Nested config loading (and its errors), checkpoints refused on a config change, stages resumed."""

from __future__ import annotations

import json

import pytest
import torch

from surgcalib.calib.checkpoint import Checkpointer, run_stages
from surgcalib.calib.config import CalibConfig, config_from_dict, load_config
from surgcalib.errors import ConfigError


def test_config_loads_nested_json_and_yaml(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"phase1": {"epochs": 2}, "render_size": [160, 128],
                                                 "loss": {"kpt": 1}}))
    cfg = load_config(tmp_path / "c.json")
    assert cfg.phase1.epochs == 2 and cfg.phase1.steps == 10 and cfg.render_size == (160, 128)
    assert cfg.loss.kpt == 1.0 and isinstance(cfg.loss.kpt, float)
    (tmp_path / "c.yaml").write_text("optim:\n  optimiser: lm\nphase2:\n  patience: 3\nmethod: surgcalib\n")
    cfg = load_config(tmp_path / "c.yaml", {"method": "pnp-kabsch"})
    assert cfg.optim.optimiser == "lm" and cfg.phase2.patience == 3 and cfg.method == "pnp-kabsch"
    assert config_from_dict(cfg.to_dict()) == cfg


def test_only_given_overrides_change_a_loaded_config(tmp_path):
    (tmp_path / "c.yaml").write_text("method: pnp-kabsch\n")
    assert load_config(tmp_path / "c.yaml", {}).method == "pnp-kabsch"
    cfg = load_config(tmp_path / "c.yaml").updated({"phase1": {"steps": 4}})
    assert cfg.method == "pnp-kabsch" and cfg.phase1.epochs == 3 and cfg.phase1.steps == 4


@pytest.mark.parametrize("text, match", [
    ("phase1:\n  epoch: 2\n", r"unknown field\(s\) \['phase1.epoch'\]"),
    ("phase1:\n  epochs: two\n", "phase1.epochs: expected an integer"),
    ("optim:\n  optimiser: sgd\n", "optim.optimiser must be one of"),
    ("init:\n  method: magic\n", "init.method must be"),
    ("init: kinematic\n", "init: expected a mapping of InitConfig"),
    ("render_size: [10, 10]\n", "render_size"),
    ("loss:\n  silh: -1\n", "loss.silh must be >= 0"),
    ("init:\n  rounds: 0\n", "init.rounds must be > 0"),
    ("init:\n  depth_range: [0.1]\n", "init.depth_range: expected 2 values"),
    ("handeye:\n  weighting: best\n", "handeye.weighting must be one of"),
    ("- 1\n- 2\n", "mapping"),
    ("a: [1, 2\n", "not valid YAML"),
])
def test_config_errors_name_file_and_field(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(p)
    assert str(info.value).startswith(str(p))
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_insertion_correction_needs_enough_frames(tmp_path):
    cfg = CalibConfig()
    n = cfg.init.insertion_min_frames
    assert cfg.init.insertion and cfg.init.use_insertion(n) and not cfg.init.use_insertion(n - 1)
    assert not cfg.updated({"init": {"insertion": False}}).init.use_insertion(10 * n)
    (tmp_path / "c.yaml").write_text("init:\n  insertion_min_frames: 20\n")
    assert load_config(tmp_path / "c.yaml").init.use_insertion(20)


def test_init_method_follows_the_method():
    assert CalibConfig().init_method == "kinematic"
    assert CalibConfig(method="pnp-kabsch").init_method == "pnp"
    assert CalibConfig().updated({"init": {"method": "pnp"}}).init_method == "pnp"


def test_checkpointer_roundtrip_and_refusals(tmp_path):
    cfg = CalibConfig().to_dict()
    p = tmp_path / "checkpoint" / "PSM1.pt"
    ck = Checkpointer(p, cfg, [0, 5])
    ck.save({"x": torch.ones(2, 9), "epoch": 1})
    assert not [f for f in p.parent.iterdir() if f != p]
    state = ck.load()
    assert state["epoch"] == 1 and torch.equal(state["x"], torch.ones(2, 9))
    assert Checkpointer(tmp_path / "none.pt", cfg, [0]).load() is None
    assert Checkpointer(None, cfg, [0]).load() is None
    other = CalibConfig().updated({"phase1": {"epochs": 9}}).to_dict()
    with pytest.raises(ConfigError, match=r"different config \(fields \[.phase1.epochs.\]\)"):
        Checkpointer(p, other, [0, 5]).load()
    with pytest.raises(ConfigError, match="different frames"):
        Checkpointer(p, cfg, [0, 6]).load()


def test_run_stages_skips_finished_stages_and_saves_after_each():
    ran, saves = [], []
    stages = [(name, lambda name=name: ran.append(name)) for name in ("init", "phase1", "handeye")]
    done = ["init"]
    run_stages(stages, done, lambda: saves.append(list(done)))
    assert ran == ["phase1", "handeye"] and done == ["init", "phase1", "handeye"]
    assert saves == [["init", "phase1"], ["init", "phase1", "handeye"]]

    def boom():
        raise RuntimeError("killed")

    done = []
    with pytest.raises(RuntimeError):
        run_stages([("init", lambda: None), ("phase1", boom)], done, lambda: None)
    assert done == ["init"]
