"""The training loop: it learns a tiny batch, resumes exactly, and reads its config from files."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch
from perception_helpers import NO_AUG, NO_REFINER, TINY, TINY_REFINER, DrawnRecording

from surgcalib.dataclass_io import from_dict, to_dict
from surgcalib.errors import ConfigError, DataError
from surgcalib.perception.dataset import frames_from_recordings
from surgcalib.perception.io import write_mask
from surgcalib.perception.layout import mask_values_to_classes
from surgcalib.perception.model import ModelConfig, load_model
from surgcalib.perception.refine_train import RefineTrainConfig
from surgcalib.perception.train import (
    PerceptionTrainConfig,
    saved_train_config,
    tip_checkpoint_path,
    tip_size,
    train_perception,
)


def _frames(n=4, masks=True):
    return frames_from_recordings([DrawnRecording(n_frames=n, masks=masks)], (64, 64), progress=False)


def test_frames_from_recordings_rescales_labels_and_masks():
    rec = DrawnRecording(n_frames=3, size=(128, 96))
    fs = frames_from_recordings([rec], (64, 64), progress=False)
    assert fs.images.shape == (3, 64, 64, 3) and fs.has_mask.all()
    assert set(np.unique(fs.masks)) <= {0, 1, 2}
    # the PSM1 pivot (id 3, channel 2) after the anisotropic resize, pixel-centre rule
    uv = rec.kp_left[0, 2]
    want = ((uv[0] + 0.5) * 64 / 128 - 0.5, (uv[1] + 0.5) * 64 / 96 - 0.5)
    np.testing.assert_allclose(fs.peaks[0, 2, 0], want, atol=1e-5)
    assert np.isnan(fs.peaks[0, 2, 1]).all()
    assert fs.source.tolist() == [[7, 0], [7, 1], [7, 2]]


def test_frames_from_recordings_reads_a_mask_folder_at_the_raw_size(tmp_path):
    rec = DrawnRecording(n_frames=2, size=(128, 96), masks=False)
    raw = DrawnRecording(n_frames=2, size=(128, 96)).masks[1]  # the same scene's mask, written to a folder
    write_mask(tmp_path, 1, raw)
    fs = frames_from_recordings([rec], (64, 64), mask_dirs={7: tmp_path}, progress=False)
    assert fs.has_mask.tolist() == [False, True]
    want = mask_values_to_classes(cv2.resize(raw, (64, 64), interpolation=cv2.INTER_NEAREST_EXACT))
    np.testing.assert_array_equal(fs.masks[1], want)
    write_mask(tmp_path, 0, np.zeros((10, 12), np.uint8))
    with pytest.raises(DataError, match=r"frame0\.png: mask is 12x10"):
        frames_from_recordings([rec], (64, 64), mask_dirs={7: tmp_path}, progress=False)


def test_overfits_a_tiny_batch(tmp_path):
    fs = _frames(4)
    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), augment=NO_AUG, epochs=40, batch_size=4, lr=3e-2,
                                warmup_steps=3, threads=1, seed=0, checkpoint_every=1000,
                                tip_refiner=NO_REFINER)
    res = train_perception(fs, cfg, tmp_path / "m.pt", progress=False)
    first, last = res.history[0], res.history[-1]
    assert last["loss"] < 0.3 * first["loss"], (first, last)
    assert last["ce"] < 0.15 * first["ce"] and last["heat"] < 0.15 * first["heat"], (first, last)
    mf = load_model(tmp_path / "m.pt")
    assert mf.train_info["complete"] and mf.train_info["epochs_done"] == 40
    assert mf.train_info["train_wall_time_s"] > 0 and mf.train_info["n_frames"] == 4


def test_resume_continues_exactly(tmp_path):
    fs = _frames(6, masks=False)  # also exercises samples without masks
    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), epochs=3, batch_size=3, threads=1, seed=3,
                                warmup_steps=2, tip_refiner=NO_REFINER)
    full = train_perception(fs, cfg, tmp_path / "full.pt", progress=False)
    part = train_perception(fs, cfg, tmp_path / "part.pt", stop_after=2, progress=False)
    assert part.epochs_done == 2 and not load_model(tmp_path / "part.pt").train_info["complete"]
    rest = train_perception(fs, cfg, tmp_path / "part.pt", resume=True, progress=False)
    assert rest.epochs_done == 3
    assert [h["loss"] for h in rest.history] == [h["loss"] for h in full.history]
    a = load_model(tmp_path / "full.pt").model.state_dict()
    b = load_model(tmp_path / "part.pt").model.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="another config"):
        train_perception(fs, dataclasses.replace(cfg, lr=1e-4), tmp_path / "part.pt", resume=True, progress=False)
    more_threads = train_perception(fs, dataclasses.replace(cfg, threads=2), tmp_path / "part.pt", resume=True,
                                    progress=False)  # the thread count is not part of the run's outcome
    assert more_threads.epochs_done == 3
    with pytest.raises(ConfigError, match="no checkpoint"):
        train_perception(fs, cfg, tmp_path / "none.pt", resume=True, progress=False)


def test_resume_takes_a_checkpoint_from_before_an_option_existed(tmp_path):
    fs = _frames(6, masks=False)
    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), epochs=2, batch_size=3, threads=1, warmup_steps=2,
                                tip_refiner=NO_REFINER)
    train_perception(fs, cfg, tmp_path / "old.pt", stop_after=1, progress=False)
    ck_path = tmp_path / "old.ckpt"
    ck = torch.load(ck_path, weights_only=False)
    del ck["config"]["mask_tip_weight"]  # as written before the option existed (it has its default here)
    torch.save(ck, ck_path)
    assert train_perception(fs, cfg, tmp_path / "old.pt", resume=True, progress=False).epochs_done == 2
    with pytest.raises(ConfigError, match="another config"):  # the default is not what this run asks for
        train_perception(fs, dataclasses.replace(cfg, mask_tip_weight=5.0), tmp_path / "old.pt", resume=True,
                         progress=False)


def test_config_from_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("epochs: 3\nmodel: {input_size: [160, 128]}\naugment: {hue_deg: 2}\nloss_weights: [1, 2, 1, 1]\n"
                 "tip_refiner: {epochs: 2, refiner: {crop_size: 64}, augment: {blur_prob: 0}}\n")
    cfg = PerceptionTrainConfig.from_file(f)
    assert cfg.epochs == 3 and cfg.model.input_size == (160, 128) and cfg.augment.hue_deg == 2
    assert cfg.loss_weights == (1.0, 2.0, 1.0, 1.0)
    assert cfg.tip_refiner.epochs == 2 and cfg.tip_refiner.refiner.crop_size == 64
    assert cfg.tip_refiner.augment.blur_prob == 0 and tip_size(cfg) == (200, 160)  # the default zoom 1.25
    assert from_dict(PerceptionTrainConfig, to_dict(cfg)) == cfg
    for text, error in (("epoch: 3", r"c.yaml: top level: unknown field\(s\) \['epoch'\]"),
                        ("tip_refiner: {epoch: 3}", r"c.yaml: tip_refiner: unknown field\(s\) \['tip_refiner.epoch'\]"),
                        ("tip_refiner: {mirror: 0.5}", r"unknown field\(s\) \['tip_refiner.mirror'\]"),
                        ("tip_refiner: {refiner: {crop_size: 40}}", "c.yaml: TipRefinerConfig.crop_size"),
                        ("loss_weights: [1, 2]", "c.yaml: loss_weights: expected 4 values"),
                        ("epochs: three", "c.yaml: epochs: expected an integer")):
        f.write_text(text + "\n")
        with pytest.raises(ConfigError, match=error):
            PerceptionTrainConfig.from_file(f)
    with pytest.raises(ConfigError, match="missing.yaml: config file not found"):
        PerceptionTrainConfig.from_file(tmp_path / "missing.yaml")


def test_a_saved_training_config_with_the_removed_options_reads_where_they_are_off():
    """A model file's ``train_info`` config from while ``mirror``, ``hard_share``, ``mask_swap``, ``orient``
    and ``other_mask`` existed reads as today's config where they are off (``mask_swap``: at any value);
    one that set any of them is rejected, naming the source and the field."""
    cfg = PerceptionTrainConfig(tip_refiner=RefineTrainConfig(refiner=TINY_REFINER, epochs=3))
    old = to_dict(cfg)
    old["tip_refiner"].update(mirror=0.0, hard_share=0.0, mask_swap=0.5)
    old["tip_refiner"]["refiner"].update(orient=False, other_mask=False)
    assert saved_train_config(old, "m.pt") == cfg
    for where, key, value in (("tip_refiner", "mirror", 0.5), ("tip_refiner", "hard_share", 0.5),
                              ("refiner", "orient", True), ("refiner", "other_mask", True)):
        bad = to_dict(cfg)
        part = bad["tip_refiner"] if where == "tip_refiner" else bad["tip_refiner"]["refiner"]
        part[key] = value
        field = f"tip_refiner.{key}" if where == "tip_refiner" else f"tip_refiner.refiner.{key}"
        with pytest.raises(ConfigError, match=rf"m.pt: {field} is {value!r}, an option that was removed"):
            saved_train_config(bad, "m.pt")


def test_time_limit_stops_after_one_epoch_and_resumes(tmp_path):
    fs = _frames(3, masks=False)
    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), augment=NO_AUG, epochs=3, batch_size=3, threads=1,
                                tip_refiner=NO_REFINER)
    res = train_perception(fs, cfg, tmp_path / "t.pt", time_limit_s=0.0, progress=False)
    assert res.epochs_done == 1 and load_model(tmp_path / "t.pt").train_info["epochs_done"] == 1
    res = train_perception(fs, cfg, tmp_path / "t.pt", resume=True, progress=False)
    assert res.epochs_done == 3


def test_frames_keep_the_tips_at_the_refiners_size():
    rec = DrawnRecording(n_frames=2, size=(128, 96))
    fs = frames_from_recordings([rec], (64, 64), progress=False, tip_size=(96, 80))
    assert fs.tip_images.shape == (2, 80, 96, 3) and fs.tip_points.shape == (2, 2, 2, 2)
    uv = rec.kp_left[1, 10]  # PSM3's first tip (id 11)
    want = ((uv[0] + 0.5) * 96 / 128 - 0.5, (uv[1] + 0.5) * 80 / 96 - 0.5)
    np.testing.assert_allclose(fs.tip_points[1, 1, 0], want, atol=1e-4)
    assert frames_from_recordings([rec], (64, 64), progress=False).tip_images is None


def test_tip_refiner_stage_trains_saves_and_resumes(tmp_path):
    """Main network, then the refiner, saved in one model file; resuming a finished run keeps it."""
    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), augment=NO_AUG, epochs=1, batch_size=3, threads=1,
                                tip_refiner=RefineTrainConfig(refiner=TINY_REFINER, augment=NO_AUG, epochs=2,
                                                              batch_size=4))
    fs = frames_from_recordings([DrawnRecording(n_frames=6)], (64, 64), progress=False, tip_size=tip_size(cfg))
    res = train_perception(fs, cfg, tmp_path / "m.pt", progress=False)
    mf = load_model(tmp_path / "m.pt")
    assert mf.refiner is not None and mf.refiner.config == TINY_REFINER and mf.train_info["complete"]
    hist = mf.train_info["tip_refiner_history"]
    assert len(hist) == 2 and res.wall_time_s > 0 and hist[-1]["wall_time_s"] > 0
    assert mf.train_info["tip_refiner_alongside"]  # trained in a second process
    assert tip_checkpoint_path(tmp_path / "m.pt").is_file()
    serial = dataclasses.replace(cfg, tip_refiner=dataclasses.replace(cfg.tip_refiner, parallel=False))
    train_perception(fs, serial, tmp_path / "s.pt", progress=False)
    ms = load_model(tmp_path / "s.pt")
    assert not ms.train_info["tip_refiner_alongside"]
    for k, v in mf.refiner.state_dict().items():  # the same refiner either way
        torch.testing.assert_close(v, ms.refiner.state_dict()[k], rtol=0, atol=0)
    for k, v in mf.model.state_dict().items():
        torch.testing.assert_close(v, ms.model.state_dict()[k], rtol=0, atol=0)
    again = train_perception(fs, cfg, tmp_path / "m.pt", resume=True, progress=False)
    assert again.epochs_done == 1
    b = load_model(tmp_path / "m.pt").refiner.state_dict()
    for k, v in mf.refiner.state_dict().items():
        torch.testing.assert_close(v, b[k], rtol=0, atol=0)
    with pytest.raises(ConfigError, match="tip refiner trains on frames at 128x128"):
        train_perception(frames_from_recordings([DrawnRecording(n_frames=2)], (64, 64), progress=False), cfg,
                         tmp_path / "x.pt", progress=False)


def test_a_failing_main_stage_stops_the_refiner_process(tmp_path, monkeypatch):
    import multiprocessing

    import surgcalib.perception.train as train_mod

    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), augment=NO_AUG, epochs=1, batch_size=3, threads=1,
                                tip_refiner=RefineTrainConfig(refiner=TINY_REFINER, augment=NO_AUG, epochs=50,
                                                              batch_size=4))
    fs = frames_from_recordings([DrawnRecording(n_frames=6)], (64, 64), progress=False, tip_size=tip_size(cfg))

    def broken(*args, **kwargs):
        raise RuntimeError("main stage broke")

    monkeypatch.setattr(train_mod, "perception_loss", broken)
    with pytest.raises(RuntimeError, match="main stage broke"):
        train_perception(fs, cfg, tmp_path / "m.pt", progress=False)
    assert not multiprocessing.active_children()
    with pytest.raises(ConfigError, match="no checkpoint"):  # checked before the refiner process starts
        train_perception(fs, cfg, tmp_path / "none.pt", resume=True, progress=False)
    assert not multiprocessing.active_children()


@pytest.mark.timeout(120)
def test_a_lock_held_by_another_thread_does_not_hang_the_refiner_process(tmp_path):
    """The refiner process starts while another thread of the caller holds a lock that the process needs
    too (tqdm's, which a progress bar takes even when disabled): a forked child would inherit it held
    and wait for ever; a fresh interpreter has its own."""
    import threading

    from tqdm import tqdm

    cfg = PerceptionTrainConfig(model=ModelConfig(**TINY), augment=NO_AUG, epochs=1, batch_size=3, threads=1,
                                tip_refiner=RefineTrainConfig(refiner=TINY_REFINER, augment=NO_AUG, epochs=1,
                                                              batch_size=4))
    fs = frames_from_recordings([DrawnRecording(n_frames=4)], (64, 64), progress=False, tip_size=tip_size(cfg))
    held, release = threading.Event(), threading.Event()

    def hold():
        with tqdm.get_lock():
            held.set()
            release.wait()

    holder = threading.Thread(target=hold)
    holder.start()
    held.wait()
    threading.Timer(2.0, release.set).start()  # the main stage's own bar waits for it until then
    train_perception(fs, cfg, tmp_path / "m.pt", progress=False)
    holder.join()
    assert load_model(tmp_path / "m.pt").train_info["tip_refiner_alongside"]
