"""PerceptionNet shapes and gradients; the model file round trip and its errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from perception_helpers import TINY_REFINER

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError
from surgcalib.perception.layout import N_CHANNELS, N_CLASSES
from surgcalib.perception.model import FORMAT, ModelConfig, PerceptionNet, load_model, save_model
from surgcalib.perception.tipnet import TipRefiner


def test_forward_shapes_and_backward(tiny_config):
    torch.manual_seed(0)
    net = PerceptionNet(tiny_config)
    x = torch.rand(2, 3, 64, 64)
    out = net(x)
    assert out.mask.shape == (2, N_CLASSES, 64, 64)
    assert out.heatmap.shape == (2, N_CHANNELS, 32, 32)
    assert out.offset.shape == (2, N_CHANNELS, 2, 32, 32)
    (out.mask.square().mean() + out.heatmap.mean() + out.offset.square().mean()).backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0


def test_stride4_and_non_square_input():
    cfg = ModelConfig(input_size=(96, 64), widths=(8, 8, 8, 8, 8), blocks=(0, 0, 0, 0, 1), decoder_width=8,
                      head_stride=4)
    out = PerceptionNet(cfg).eval()(torch.rand(1, 3, 64, 96))
    assert out.heatmap.shape[-2:] == (16, 24) and out.mask.shape[-2:] == (64, 96)


def test_config_validation():
    with pytest.raises(ConfigError, match="multiples of 32"):
        ModelConfig(input_size=(100, 64))
    with pytest.raises(ConfigError, match="head_stride"):
        ModelConfig(head_stride=8)
    with pytest.raises(ConfigError, match=r"m.pt: config: unknown field\(s\) \['config.width'\]"):
        from_dict(ModelConfig, {"width": 3}, "m.pt", "config.")


def test_save_load_round_trip(tmp_path, tiny_config):
    torch.manual_seed(1)
    net = PerceptionNet(tiny_config)
    net.train()
    net(torch.rand(2, 3, 64, 64))  # move BatchNorm running stats off their defaults
    net.eval()
    path = tmp_path / "m.pt"
    save_model(path, net, {"train_wall_time_s": 12.5})
    mf = load_model(path)
    assert mf.config == tiny_config and mf.train_info["train_wall_time_s"] == 12.5 and not mf.model.training
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        a, b = net(x), mf.model(x)
    for ta, tb in zip(a, b):
        torch.testing.assert_close(ta, tb, rtol=0, atol=0)
    assert not (tmp_path / "m.pt.tmp").exists()


def test_malformed_model_files(tmp_path, tiny_config):
    with pytest.raises(ConfigError, match="not found"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"definitely not a torch file")
    with pytest.raises(ConfigError, match="junk.pt: not a readable torch file"):
        load_model(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ConfigError, match="not a surgcalib perception model"):
        load_model(other)
    good = PerceptionNet(tiny_config)
    newer = tmp_path / "newer.pt"
    torch.save({"format": FORMAT, "version": 99, "config": to_dict(tiny_config),
                "state_dict": good.state_dict()}, newer)
    with pytest.raises(ConfigError, match="version 99"):
        load_model(newer)
    wrong = tmp_path / "wrong.pt"
    cfg = to_dict(tiny_config)
    cfg["decoder_width"] = 16
    torch.save({"format": FORMAT, "version": 1, "config": cfg, "state_dict": good.state_dict()}, wrong)
    with pytest.raises(ConfigError, match="wrong.pt: weights do not match"):
        load_model(wrong)


def test_model_file_with_a_tip_refiner_and_version_1_files(tmp_path, tiny_config):
    net = PerceptionNet(tiny_config).eval()
    torch.manual_seed(2)
    ref = TipRefiner(TINY_REFINER).eval()
    save_model(tmp_path / "m.pt", net, {}, refiner=ref)
    mf = load_model(tmp_path / "m.pt")
    assert mf.version == 2 and mf.refiner is not None and not mf.refiner.training
    x = torch.rand(1, 4, 32, 32)
    with torch.no_grad():
        for a, b in zip(ref(x), mf.refiner(x)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    v1 = tmp_path / "v1.pt"  # as written before the tip refiner existed
    torch.save({"format": FORMAT, "version": 1, "config": to_dict(tiny_config), "state_dict": net.state_dict(),
                "train_info": {}}, v1)
    assert load_model(v1).refiner is None
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["tip_refiner"]["config"]["decoder_width"] = 16
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(ConfigError, match="bad.pt: tip-refiner weights do not match"):
        load_model(tmp_path / "bad.pt")
    blob["tip_refiner"] = {"config": 3}
    torch.save(blob, tmp_path / "bad2.pt")
    with pytest.raises(ConfigError, match="bad2.pt: 'tip_refiner' must hold"):
        load_model(tmp_path / "bad2.pt")
    rgb = TipRefiner(dataclasses.replace(TINY_REFINER, arm_mask=False))  # as saved before the arm-mask input
    cfg = to_dict(rgb.config)
    del cfg["arm_mask"]
    blob["tip_refiner"] = {"config": cfg, "state_dict": rgb.state_dict()}
    torch.save(blob, tmp_path / "rgb.pt")
    assert load_model(tmp_path / "rgb.pt").refiner.in_channels == 3
    blob["config"]["head_stride"] = "2"
    torch.save(blob, tmp_path / "typed.pt")
    with pytest.raises(ConfigError, match=r"typed.pt: config.head_stride: expected an integer"):
        load_model(tmp_path / "typed.pt")


def test_a_refiner_saved_with_the_removed_options_loads_where_they_are_off(tmp_path, tiny_config):
    """``orient`` and ``other_mask`` (docs/decisions/0002): a model file that stores them off loads the same
    refiner; one that stores either on is rejected, naming the file and the field and what to do."""
    torch.manual_seed(3)
    ref = TipRefiner(TINY_REFINER).eval()
    save_model(tmp_path / "m.pt", PerceptionNet(tiny_config).eval(), {}, refiner=ref)
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["tip_refiner"]["config"].update(orient=False, other_mask=False)  # as saved while the options existed
    torch.save(blob, tmp_path / "old.pt")
    old = load_model(tmp_path / "old.pt").refiner
    assert old.config == TINY_REFINER
    x = torch.rand(1, 4, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(old(x)[0], ref(x)[0], rtol=0, atol=0)
    for name in ("orient", "other_mask"):
        blob["tip_refiner"]["config"].update({"orient": False, "other_mask": False, name: True})
        torch.save(blob, tmp_path / f"{name}.pt")
        with pytest.raises(ConfigError, match=rf"{name}.pt: tip_refiner.config.{name} is True, an option that was "
                                              r"removed .*retrain the refiner"):
            load_model(tmp_path / f"{name}.pt")
