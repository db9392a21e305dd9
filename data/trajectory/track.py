"""Mask tracking: SAM2 (transformers' `Sam2VideoModel` and `Sam2VideoInferenceSession`) from box prompts.

Every object (the manipulated object, each agent box) gets an id, is prompted with its box on the
frame it was detected in, and is propagated forward to the last frame and backward to the first.

The frames are prepared here as `Sam2VideoProcessor` prepares them (resize to the model's square
input, scale to [0, 1], normalise with the processor's mean and std, ImageNet's by default; a box
becomes two points labelled 2 and 3 in input pixels), and the low-resolution mask logits are
resized back bilinearly as its `post_process_masks` does: that processor needs torchvision, which
this package does not depend on. The mean, std and size are read from the model directory's
(video_)preprocessor_config.json when it has one.

transformers 5.17.0 (the GPU hosts' image) builds `Sam2VideoConfig.mask_decoder_config` from a dict as a
`Sam2VideoPromptEncoderConfig` (configuration_sam2_video.py), so that every SAM2 video checkpoint fails to
load ('no attribute num_multimask_outputs'); `sam2_video_config` reads the config with that part rebuilt
from its config.json, which is the same config on the versions without the bug.
"""

from __future__ import annotations

import json
import os

import numpy as np
import torch
import torch.nn.functional as F

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _processor_settings(path: str, image_size: int) -> tuple[int, tuple, tuple]:
    for name in ("video_preprocessor_config.json", "preprocessor_config.json"):
        file = os.path.join(path, name)
        if os.path.isfile(file):
            with open(file) as f:
                settings = json.load(f)
            size = settings.get("size") or {}
            return (int(size.get("height", image_size)), tuple(settings.get("image_mean", IMAGENET_MEAN)),
                    tuple(settings.get("image_std", IMAGENET_STD)))
    return image_size, IMAGENET_MEAN, IMAGENET_STD


def sam2_video_config(path: str):
    """`Sam2VideoConfig` of a directory or hub id, its mask decoder config built as one (see the module doc)."""
    from transformers import Sam2VideoConfig, Sam2VideoMaskDecoderConfig

    config = Sam2VideoConfig.from_pretrained(path)
    if not isinstance(config.mask_decoder_config, Sam2VideoMaskDecoderConfig):
        raw, _ = Sam2VideoConfig.get_config_dict(path)
        config.mask_decoder_config = Sam2VideoMaskDecoderConfig(**(raw.get("mask_decoder_config") or {}))
    return config


class Tracker:
    """SAM2 video tracking from a directory or hub id."""

    def __init__(self, path: str, *, device: torch.device, dtype: torch.dtype, mask_threshold: float = 0.0):
        from transformers import Sam2VideoModel

        config = sam2_video_config(path)
        self.model = Sam2VideoModel.from_pretrained(path, config=config, dtype=dtype).to(device).eval()
        local = path if os.path.isdir(path) else ""
        self.size, self.mean, self.std = _processor_settings(local, int(self.model.config.image_size))
        self.device, self.dtype, self.mask_threshold = device, dtype, mask_threshold

    def _pixels(self, video: np.ndarray) -> torch.Tensor:
        frames = torch.from_numpy(video).permute(0, 3, 1, 2).float() / 255.0
        frames = F.interpolate(frames, size=(self.size, self.size), mode="bilinear", align_corners=False,
                               antialias=True)
        mean = torch.tensor(self.mean).view(1, 3, 1, 1)
        std = torch.tensor(self.std).view(1, 3, 1, 1)
        return (frames - mean) / std

    @torch.inference_mode()
    def __call__(self, video: np.ndarray, boxes: list[np.ndarray], frame_idx: int) -> np.ndarray:
        """video uint8 [F, H, W, 3], one box per object on frame `frame_idx` -> bool masks [objects, F, H, W]."""
        from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceSession

        num_frames, height, width = video.shape[:3]
        session = Sam2VideoInferenceSession(
            video=self._pixels(video), video_height=height, video_width=width, inference_device=self.device,
            inference_state_device=self.device, video_storage_device=self.device, dtype=self.dtype)
        scale = torch.tensor([self.size / width, self.size / height])
        ids = list(range(1, len(boxes) + 1))
        for obj_id, box in zip(ids, boxes):
            corners = torch.as_tensor(np.asarray(box, np.float32)).view(1, 1, 2, 2) * scale
            session.add_point_inputs(session.obj_id_to_idx(obj_id), frame_idx, {
                "point_coords": corners, "point_labels": torch.tensor([[[2, 3]]], dtype=torch.int32)})
            session.remove_mask_inputs(session.obj_id_to_idx(obj_id), frame_idx)
        session.obj_with_new_inputs = list(ids)
        logits: dict[int, torch.Tensor] = {}
        for reverse in (False, True):
            for out in self.model.propagate_in_video_iterator(session, start_frame_idx=frame_idx, reverse=reverse):
                logits[out.frame_idx] = out.pred_masks.float().cpu()  # [objects, 1, h, w]
        masks = np.zeros((len(boxes), num_frames, height, width), bool)
        for t, low in logits.items():
            high = F.interpolate(low, size=(height, width), mode="bilinear", align_corners=False)[:, 0]
            masks[:, t] = (high > self.mask_threshold).numpy()
        return masks
