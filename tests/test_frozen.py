"""The frozen-feature recipes against diffusers' own WanVACEPipeline on the same (tiny) components.

Training must feed the backbone what inference will: the same prompt embeddings, the same
normalised latents and the same 96-channel VACE context (inactive, reactive, 8x8-unshuffled mask).
"""

from __future__ import annotations

import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler, WanVACEPipeline

from model.frozen import build_frozen, conditioning_video
from model.image_input import letterbox


@pytest.fixture(scope="module")
def parts():
    backbone, frozen = build_frozen(preset="tiny", pretrained=None, image_encoder=None, max_text_len=None, seed=0)
    pipe = WanVACEPipeline(
        tokenizer=frozen.tokenizer,
        text_encoder=frozen.text_encoder,
        vae=frozen.vae,
        scheduler=FlowMatchEulerDiscreteScheduler(shift=5.0),
        transformer=backbone,
    )
    return pipe, frozen


def _clip(frames=9, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    video = torch.rand(1, 3, frames, size, size, generator=g) * 2 - 1
    mask = torch.zeros(1, 1, frames, size, size)
    mask[..., 4:20, 8:28] = 1.0
    mask[:, :, 0] = 0.0  # a frame without the agent
    return video, mask


def test_vace_context_matches_pipeline(parts):
    pipe, frozen = parts
    video, mask = _clip()
    cond = conditioning_video(video, mask)
    with torch.no_grad():
        latents = pipe.prepare_video_latents(cond, mask, reference_images=[[]], device=torch.device("cpu"))
        masks = pipe.prepare_masks(mask, reference_images=[[]])
    reference = torch.cat([latents, masks], dim=1)
    ours = frozen.vace_context(cond, mask)
    assert ours.shape == reference.shape == (1, 96, 3, 4, 4)
    torch.testing.assert_close(ours, reference.float(), rtol=0, atol=0)


def test_conditioning_video_removes_only_the_agent():
    video, mask = _clip()
    cond = conditioning_video(video, mask)
    assert torch.all(cond[mask.expand_as(video) > 0.5] == 0)
    assert torch.equal(cond[mask.expand_as(video) <= 0.5], video[mask.expand_as(video) <= 0.5])


def test_video_latents_match_pipeline_unmasked_recipe(parts):
    pipe, frozen = parts
    video, _ = _clip(seed=1)
    with torch.no_grad():
        # prepare_video_latents without a mask: the VAE mode, normalised (the reconstruction target).
        mean = torch.tensor(pipe.vae.config.latents_mean).view(1, 16, 1, 1, 1)
        inv_std = 1.0 / torch.tensor(pipe.vae.config.latents_std).view(1, 16, 1, 1, 1)
        reference = (pipe.vae.encode(video).latent_dist.mode() - mean) * inv_std
    torch.testing.assert_close(frozen.encode_video(video), reference, rtol=0, atol=0)


def test_prompt_features_match_pipeline(parts):
    pipe, frozen = parts
    prompts = ["pick up the red cube", "push the   blue box &amp; turn it left"]
    with torch.no_grad():
        reference = pipe._get_t5_prompt_embeds(prompts, max_sequence_length=frozen.max_text_len, device="cpu")
    ours, mask = frozen.encode_text(prompts)
    torch.testing.assert_close(ours, reference, rtol=0, atol=0)
    lengths = mask.sum(dim=1)
    assert lengths.tolist() == [6, 9]  # words + </s>; "&amp;" is unescaped to one "&" token
    assert torch.all(ours[0, 6:] == 0)


def test_image_features_are_penultimate_clip_layer(parts):
    _, frozen = parts
    images = torch.randint(0, 256, (2, 48, 40, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    feats = frozen.encode_image(images)
    size = frozen.image_encoder.config.image_size // frozen.image_encoder.config.patch_size
    assert feats.shape == (2, size * size + 1, frozen.image_encoder.config.hidden_size)
    # The processor after the one letterbox (model/image_input.py): a 48x40 image is padded, not centre-cropped.
    crop = frozen.image_processor.crop_size["height"]
    boxed = [letterbox(image, crop) for image in images.numpy()]
    pixels = frozen.image_processor(images=boxed, return_tensors="pt").pixel_values
    cropped = frozen.image_processor(images=list(images.numpy()), return_tensors="pt").pixel_values
    with torch.no_grad():
        hidden = frozen.image_encoder(pixel_values=pixels, output_hidden_states=True).hidden_states
        unboxed = frozen.image_encoder(pixel_values=cropped, output_hidden_states=True).hidden_states
    torch.testing.assert_close(feats, hidden[-2])
    assert not torch.allclose(feats, hidden[-1])
    assert not torch.allclose(feats, unboxed[-2])  # the processor alone would crop the image's ends away


def test_pixels_converts_uint8_channels_last_on_the_device():
    from model.frozen import pixels

    video = torch.zeros(2, 5, 4, 6, 3, dtype=torch.uint8)
    video[0, 1, 2, 3] = torch.tensor([0, 255, 51], dtype=torch.uint8)
    mask = torch.zeros(2, 5, 4, 6, dtype=torch.bool)
    mask[1, 4, 0, 0] = True
    v, m = pixels(dict(video=video, mask=mask), device=torch.device("cpu"), dtype=torch.float32)
    assert v.shape == (2, 3, 5, 4, 6) and m.shape == (2, 1, 5, 4, 6)
    assert v[0, :, 1, 2, 3].tolist() == pytest.approx([-1.0, 1.0, 51 / 127.5 - 1])
    assert m.sum() == 1 and m[1, 0, 4, 0, 0] == 1.0
