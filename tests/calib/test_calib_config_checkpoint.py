"""Config loading (and its errors) and atomic checkpoints with refusal on a config change."""

from __future__ import annotations

import json

import pytest
import torch

from surgcalib.calib.checkpoint import load_checkpoint, save_checkpoint
from surgcalib.calib.config import CalibConfig, load_config
from surgcalib.errors import ConfigError


def test_config_loads_json_and_yaml(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"phase1_epochs": 2, "render_size": [160, 128],
                                                 "lambda_kpt": 1}))
    cfg = load_config(tmp_path / "c.json")
    assert cfg.phase1_epochs == 2 and cfg.render_size == (160, 128) and cfg.lambda_kpt == 1.0
    (tmp_path / "c.yaml").write_text("optimiser: lm\nphase2_patience: 3\n")
    cfg = load_config(tmp_path / "c.yaml", method="pnp-kabsch")
    assert cfg.optimiser == "lm" and cfg.phase2_patience == 3 and cfg.method == "pnp-kabsch"
    assert CalibConfig(**cfg.to_dict()) == cfg


@pytest.mark.parametrize("text, match", [
    ("phase1_epoch: 2\n", "unknown CalibConfig field"),
    ("phase1_epochs: two\n", "phase1_epochs must be an integer"),
    ("optimiser: sgd\n", "optimiser must be one of"),
    ("init: magic\n", "init must be"),
    ("render_size: [10, 10]\n", "render_size"),
    ("lambda_silh: -1\n", "lambda_silh must be >= 0"),
    ("init_bundle: [4]\n", "init_bundle must be"),
    ("init_rounds: 0\n", "init_rounds must be >= 1"),
    ("- 1\n- 2\n", "mapping"),
    ("a: [1, 2\n", "not valid YAML"),
])
def test_config_errors_name_file_and_field(tmp_path, text, match):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(p)
    assert "bad.yaml" in str(info.value)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")


def test_checkpoint_roundtrip_and_refusals(tmp_path):
    cfg = CalibConfig().to_dict()
    p = tmp_path / "checkpoint" / "PSM1.pt"
    save_checkpoint(p, {"stage": "phase1", "config": cfg, "frames": [0, 5], "x": torch.ones(2, 9),
                        "epoch": 1})
    assert not list(p.parent.glob("*.tmp"))
    state = load_checkpoint(p, cfg, [0, 5])
    assert state["epoch"] == 1 and torch.equal(state["x"], torch.ones(2, 9))
    assert load_checkpoint(tmp_path / "none.pt", cfg, [0]) is None
    with pytest.raises(ConfigError, match="phase1_epochs"):
        load_checkpoint(p, {**cfg, "phase1_epochs": 9}, [0, 5])
    with pytest.raises(ConfigError, match="different frames"):
        load_checkpoint(p, cfg, [0, 6])
    with pytest.raises(ValueError, match="stage"):
        save_checkpoint(p, {"stage": "bogus"})


def test_insertion_correction_needs_enough_frames(tmp_path):
    cfg = CalibConfig()
    n = cfg.init_insertion_min_frames
    assert cfg.init_insertion and cfg.use_insertion(n) and not cfg.use_insertion(n - 1)
    assert not CalibConfig(init_insertion=False).use_insertion(10 * n)
    (tmp_path / "c.yaml").write_text("init_insertion_min_frames: 20\n")
    assert load_config(tmp_path / "c.yaml").use_insertion(20)


def test_bundle_adjustment_follows_the_insertion_threshold(tmp_path):
    (tmp_path / "c.yaml").write_text("init_bundle: [3]\ninit_insertion_min_frames: 20\n")
    cfg = load_config(tmp_path / "c.yaml")
    assert cfg.init_bundle == (3,) and cfg.use_bundle(20) == (3,) and cfg.use_bundle(19) == ()
    assert CalibConfig(init_bundle=[2, 3]).init_bundle == (2, 3)
    assert CalibConfig(**cfg.to_dict()) == cfg

