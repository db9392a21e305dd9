"""Decoded samples -> the batch dict the trainer consumes, and the integer ids of label strings.

One format for every reader: the training stream (data/stream.py), the one-pass reader
(data/onepass.py) and precompute (data/precompute.py) all batch through `collate`. Raw samples give
video, mask, motion, objects and the embodiment image; precomputed samples give the frozen models'
features instead. Labels (task, embodiment) become `label_id`s, stable across processes and runs.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch


def label_id(s: str) -> int:
    """Stable integer id of a label string (CRC-32 of its UTF-8 bytes): same in every process and run."""
    return zlib.crc32(s.encode("utf-8"))


def collate(samples: list[dict]) -> dict:
    """Decoded samples (`decode_sample` output) -> the batch dict the trainer consumes.

    video uint8 [B, F, H, W, 3] RGB and mask bool [B, F, H, W], as decoded (the frozen models' side,
    model/frozen.py, moves them to the device first and converts there: 4x fewer bytes to copy than
    float32 channels-first), motion [B, F, hands, 10], objects [B, F, objects, 9], embodiment_image
    uint8 [B, h, w, 3], task_label / embodiment_label int64 [B], key / prompt / meta lists.
    """
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    kinds = {"features" in s for s in samples}
    if len(kinds) > 1:
        raise ValueError(f"a batch mixes raw and precomputed samples (keys {[s['key'] for s in samples]})")
    if kinds == {True}:
        return _collate_precomputed(samples)

    def stack(name):
        shapes = {s[name].shape for s in samples}
        if len(shapes) > 1:
            raise ValueError(f"{name} shapes differ within a batch: {sorted(shapes)} "
                             f"(keys {[s['key'] for s in samples]})")
        return torch.from_numpy(np.stack([s[name] for s in samples]))

    metas = [s["meta"] for s in samples]
    return {
        "key": [s["key"] for s in samples],
        "video": stack("video"),
        "mask": stack("mask"),
        "motion": stack("motion").to(torch.float32),
        "objects": stack("objects").to(torch.float32),
        "embodiment_image": stack("embodiment_image").to(torch.uint8),
        "prompt": [m["prompt"] for m in metas],
        "task_label": torch.tensor([label_id(m["task"]) for m in metas], dtype=torch.int64),
        "embodiment_label": torch.tensor([label_id(m["embodiment"]) for m in metas], dtype=torch.int64),
        "meta": metas,
    }


def _collate_precomputed(samples: list[dict]) -> dict:
    """Precomputed samples -> {key, features: {name: [B, ...]}, prompt, labels, meta}."""
    names = samples[0]["features"].keys()
    features = {}
    for name in names:
        shapes = {tuple(s["features"][name].shape) for s in samples}
        if len(shapes) > 1:
            raise ValueError(f"features.{name} shapes differ within a batch: {sorted(shapes)}")
        features[name] = torch.stack([s["features"][name] for s in samples])
    metas = [s["meta"] for s in samples]
    return {
        "key": [s["key"] for s in samples],
        "features": features,
        "prompt": [m["prompt"] for m in metas],
        "task_label": torch.tensor([label_id(m["task"]) for m in metas], dtype=torch.int64),
        "embodiment_label": torch.tensor([label_id(m["embodiment"]) for m in metas], dtype=torch.int64),
        "meta": metas,
    }
