"""What a transfer (a clip rendered with another embodiment's z_emb) is measured against, shared by
evaluation.evaluate and the in-run validation (evaluation/validation.py).

- `cut_counterparts`: the counterparts (data.synthetic --counterparts, data/counterparts.py) of held-out clips,
  cut as the stream cut each clip, so that they compare frame for frame with what the model renders.
- `against_counterpart`: a transfer against the counterpart of its target embodiment, over the frame and in the
  agent region (the union of the source's and the counterpart's dilated agent masks: PSNR over its pixels, SSIM
  and LPIPS over its bbox, all frames).
- `agent_crop`: an agent image of a clip from an agent mask, the crop data.trajectories stores as a clip's
  embodiment image without a catalogue (data/embodiment_image.py `agent_box` + `box_crop`: the mask's bbox in
  the frame where it is largest, letterboxed); the transfer probe's input.
"""

from __future__ import annotations

import numpy as np
import torch

from data.counterparts import counterparts_of, cut_like
from data.embodiment_image import agent_box, box_crop
from evaluation import metrics as M
from evaluation.lpips import lpips_video


def cut_counterparts(shards: str, batches: list[dict], *, num_frames: int, height: int,
                     width: int) -> tuple[dict, str | None]:
    """({key: {embodiment: {"video" uint8 [F, H, W, 3], "mask" bool [F, H, W]}}} for the clips among `batches`
    (batch size 1, as held_out_batches yields them) that have counterparts, cut as each clip was; and None or why
    none could be looked for (data/counterparts.py)."""
    metas = {b["key"][0]: b["meta"][0] for b in batches}
    found, why = counterparts_of(shards, list(metas))
    cut = {}
    for key, by_embodiment in found.items():
        try:
            cut[key] = {embodiment: cut_like(c, metas[key], num_frames=num_frames, height=height, width=width)
                        for embodiment, c in by_embodiment.items()}
        except ValueError as exc:
            raise ValueError(f"{shards}: sample {key}: its counterparts cannot be cut as the clip was ({exc})") from None
    return cut, why


def against_counterpart(fake: torch.Tensor, target: dict, source_mask: torch.Tensor, lpips_model=None) -> dict:
    """A transfer (uint8 [F, H, W, 3]) against the counterpart of its target embodiment (a `cut_counterparts`
    entry): psnr, ssim (and lpips with `lpips_model`) over the frame; agent_psnr, agent_ssim, agent_lpips in the
    agent region and its share of the pixels, agent_fraction. None where a value cannot be computed (an empty
    region, a bbox under the 11-pixel SSIM window, frames or a region too small for LPIPS' AlexNet trunk)."""
    real = torch.from_numpy(target["video"])
    region = source_mask.bool() | torch.from_numpy(target["mask"])
    f, r = fake.float() / 255, real.float() / 255
    agent = M.agent_region(f, r, region)
    row = dict(psnr=M.psnr(f, r), ssim=M.ssim(f, r), agent_psnr=agent["psnr"], agent_ssim=agent["ssim"],
               agent_fraction=agent["fraction"], lpips=None, agent_lpips=None)
    if lpips_model is not None:
        try:
            row["lpips"] = lpips_video(lpips_model, fake[None], real[None])
            if agent["box"] is not None:
                y0, y1, x0, x1 = agent["box"]
                row["agent_lpips"] = lpips_video(lpips_model, fake[None, :, y0:y1, x0:x1], real[None, :, y0:y1, x0:x1])
        except ValueError:  # frames or the region too small for the AlexNet trunk: left None
            pass
    return row


def agent_crop(video: torch.Tensor, mask: torch.Tensor, size: int) -> np.ndarray | None:
    """uint8 [size, size, 3]: the pixels of `video` (uint8 [F, H, W, 3]) in the bbox of `mask` (bool [F, H, W]) in
    the frame where the mask is largest, letterboxed; None when no frame has a mask pixel."""
    found = agent_box(mask.numpy())
    if found is None:
        return None
    frame, box = found
    return box_crop(np.ascontiguousarray(video[frame].numpy()), box, size)
