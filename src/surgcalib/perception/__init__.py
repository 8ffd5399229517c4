"""Perception: instrument masks and SurgPose keypoints from endoscope images.

What this subpackage owns:

- :mod:`~surgcalib.perception.model`: the built-in compact multi-task network (per-arm instrument mask
  logits + keypoint heatmaps with sub-pixel offsets) and its saved-model file format.
- :mod:`~surgcalib.perception.train`: training from recordings (labels from the keypoint YAML files,
  masks from ``masks_left/`` or a user's mask folder), with endoscope-style augmentation; its
  configuration and checkpoint files in :mod:`~surgcalib.perception.train_config`, the tip refiner's
  stage in :mod:`~surgcalib.perception.train_tips`.
- :mod:`~surgcalib.perception.tipnet`, :mod:`~surgcalib.perception.window`,
  :mod:`~surgcalib.perception.refine_train`, :mod:`~surgcalib.perception.refine`: the jaw-tip refiner
  (a second network on a zoomed window about each arm's jaws): its network, its windows, its training
  and its inference.
- :mod:`~surgcalib.perception.detector`: a loaded model run on frames (the main network, then the
  tip refiner).
- :mod:`~surgcalib.perception.detect`: running a model over a recording and writing SurgPose-format
  keypoint YAML (+ a confidence sidecar) and ``masks_left/``-format PNGs.
- :mod:`~surgcalib.perception.sam2`: an adapter that drives a user's SAM 2 video predictor with keypoint
  prompts and writes its masks in the same format (the predictor built by
  :mod:`~surgcalib.perception.sam2_build`).
- :mod:`~surgcalib.perception.metrics`: PCK, per-id error and mask IoU used by the benchmark.

Image coordinates follow ``docs/conventions.md`` (pixel centres at integers). Design notes:
``docs/perception.md``.
"""
