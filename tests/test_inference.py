"""inference/: a fresh export (closed injection) samples exactly as diffusers' WanVACEPipeline; the export is
self-describing (sampler defaults, backbone weights hash, conditioning version) and refused clearly when not."""

from __future__ import annotations

import dataclasses
import inspect
import json
import warnings

import numpy as np
import pytest
import torch
from diffusers import FlowMatchEulerDiscreteScheduler, UniPCMultistepScheduler, WanVACEPipeline

import inference
from inference.pipeline import read_image as inference_read_image
from checkpoints.export import load_exported, write_export
from core.config import WAN_NEGATIVE_PROMPT, ClubConfig, ModelConfig, SamplerConfig
from data.synthetic import world as synthetic
from model import build, presets
from model.frozen import conditioning_video, pixels

STEPS = 3


def _fresh_export(path, **model):
    m = ModelConfig(preset="tiny", **model)
    net, _ = build.build(m, torch.device("cpu"))
    return write_export(path, model=net, club=build.club_estimator(m, ClubConfig()), model_config=m,
                        club_config=ClubConfig(), training={})


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    return _fresh_export(tmp_path_factory.mktemp("inference") / "export")


@pytest.fixture(scope="module")
def pipe(export):
    return inference.load(export)


def _clip(index=0, frames=5, size=32):
    return synthetic.render_clip(index=index, seed=0, frames=frames, height=size, width=size, fps=15.0, image_size=32)


def _batch(clip):
    return dict(video=torch.from_numpy(clip.video)[None], mask=torch.from_numpy(clip.mask)[None],
                motion=torch.from_numpy(clip.motion)[None], objects=torch.from_numpy(clip.objects)[None],
                prompt=[clip.meta["prompt"]])


@pytest.mark.parametrize("scheduler", ["unipc", "euler"])
def test_closed_injection_equals_wan_vace_pipeline(pipe, scheduler):
    """Same tiny backbone, inputs, scheduler, guidance (5.0 with Wan's negative prompt) and seed: diffusers'
    WanVACEPipeline, given the same VACE inputs (the source with the agent greyed out, the agent mask), gives the
    same latents (max abs diff 0.0 here) and the same decoded frames: ours are uint8, the pipeline's float in
    [0, 1], and |ours - 255 * theirs| <= 0.5 is the rounding to uint8 alone (0.49997 measured)."""
    clip, robot = _clip(0), _clip(1).embodiment_image
    settings = pipe.settings.replace(steps=STEPS, scheduler=scheduler)
    ours = pipe.generate(_batch(clip), seeds=[7], embodiment_image=robot, settings=settings)

    parts = presets.tiny_components(seed=0)  # the backbone the export names, VACE branch included
    sched = (UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=settings.shift)
             if scheduler == "unipc" else FlowMatchEulerDiscreteScheduler(shift=settings.shift))
    ref = WanVACEPipeline(tokenizer=parts["tokenizer"], text_encoder=parts["text_encoder"], vae=parts["vae"],
                          transformer=parts["transformer"], scheduler=sched)
    ref.set_progress_bar_config(disable=True)
    video, mask = pixels(_batch(clip), device=torch.device("cpu"), dtype=torch.float32)
    kw = dict(prompt=clip.meta["prompt"], negative_prompt=WAN_NEGATIVE_PROMPT,
              video=conditioning_video(video, mask).permute(0, 2, 1, 3, 4),  # [B, F, C, H, W] in [-1, 1]
              mask=mask.expand(-1, 3, -1, -1, -1).permute(0, 2, 1, 3, 4), height=32, width=32, num_frames=5,
              num_inference_steps=STEPS, guidance_scale=settings.guidance_scale, max_sequence_length=16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # a [-1, 1] tensor video: passed through as it is
        latents = ref(**kw, generator=torch.Generator().manual_seed(7), output_type="latent").frames
        frames = ref(**kw, generator=torch.Generator().manual_seed(7), output_type="np").frames
    assert (latents - ours["latents"]).abs().max().item() <= 1e-6
    assert np.abs(frames[0] * 255 - ours["frames"][0].numpy()).max() <= 0.5 + 1e-3


def test_defaults_are_wan_vace_pipelines(export, pipe):
    call = inspect.signature(WanVACEPipeline.__call__).parameters
    assert pipe.settings.steps == call["num_inference_steps"].default == 50
    assert pipe.settings.guidance_scale == call["guidance_scale"].default == 5.0
    assert pipe.settings.vace_scale == call["conditioning_scale"].default == 1.0
    assert pipe.settings.scheduler == "unipc" and pipe.settings.shift == 3.0  # the published scheduler at 480p
    assert pipe.settings.negative_prompt == WAN_NEGATIVE_PROMPT
    config = json.loads((export / "config.json").read_text())
    assert config["sampler"] == dict(dataclasses.asdict(SamplerConfig()), vace_scale=1.0)
    assert config["conditioning"]["version"] == 1
    assert config["backbone"]["weights_hash"] == build.weights_hash(pipe.model.backbone)
    # The published scheduler config (as save_tiny_published writes it) is what "unipc" builds.
    published = UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=3.0)
    from inference.sampler import make_scheduler

    assert dict(make_scheduler("unipc", shift=3.0).config) == dict(published.config)


def test_edit_one_clip_seeded_and_z_emb_equals_image(pipe):
    clip, robot = _clip(2), _clip(3).embodiment_image
    kw = dict(video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects, prompt=clip.meta["prompt"],
              steps=1)
    a = pipe.edit(**kw, embodiment_image=robot, seed=1)
    assert a.dtype == np.uint8 and a.shape == clip.video.shape
    assert np.array_equal(a, pipe.edit(**kw, z_emb=pipe.embodiment_embedding(robot), seed=1))
    assert not np.array_equal(a, pipe.edit(**kw, embodiment_image=robot, seed=2))
    with pytest.raises(ValueError, match="frames: 4 is not 4k\\+1"):
        pipe.edit(**dict(kw, video=clip.video[:4], mask=clip.mask[:4]), embodiment_image=robot)
    with pytest.raises(ValueError, match="scheduler"):
        pipe.edit(**kw, embodiment_image=robot, scheduler="ddim")


def test_a_non_square_robot_photo_gives_training_and_inference_the_same_z_emb(pipe, tmp_path):
    """Training sees a catalogue photo as ingest stored it (letterboxed to the shards' image size, here the CLIP
    crop size as data.ingest's default is for the real CLIP) and inference sees the raw file: one z_emb."""
    import cv2
    import yaml

    from data.embodiment_image import load_catalogue

    photo = np.random.default_rng(0).integers(0, 256, (24, 56, 3), dtype=np.uint8)  # wider than high
    cv2.imwrite(str(tmp_path / "robot.png"), photo[..., ::-1])
    (tmp_path / "catalogue.yaml").write_text(yaml.safe_dump(
        {"embodiments": {"robot": [{"file": "robot.png", "provenance": "a test photo"}]}}))
    catalogue = load_catalogue(str(tmp_path / "catalogue.yaml"))
    side = pipe.frozen.image_processor.crop_size["height"]
    stored = catalogue.image(catalogue.choose("robot", "clip-0"), side)  # the shard's embodiment.png
    with torch.no_grad():
        training = pipe.model.embodiment_encoder(pipe.frozen.encode_image(torch.from_numpy(stored)[None]).float())
    inference = pipe.embodiment_embedding(inference_read_image(tmp_path / "robot.png"))
    assert torch.equal(training, inference)
    # What inference did before: the processor alone, which centre-crops away both ends of the photo.
    cropped = pipe.frozen.image_processor(images=[photo], return_tensors="pt", input_data_format="channels_last")
    with torch.no_grad():
        hidden = pipe.frozen.image_encoder(pixel_values=cropped.pixel_values,
                                           output_hidden_states=True).hidden_states[-2]
        assert not torch.allclose(pipe.model.embodiment_encoder(hidden.float()), inference, atol=1e-4)


def test_not_an_image_is_refused(tmp_path):
    (tmp_path / "robot.png").write_text("not a png")
    with pytest.raises(ValueError, match="robot.png: not an image"):
        inference.read_image(tmp_path / "robot.png")
    with pytest.raises(FileNotFoundError, match="nope.png"):
        inference.read_image(tmp_path / "nope.png")


def test_missing_files_and_keys_are_named(tmp_path):
    out = _fresh_export(tmp_path / "export")
    (out / "model.safetensors").rename(tmp_path / "moved")
    with pytest.raises(FileNotFoundError, match="missing model.safetensors"):
        inference.load(out)
    (tmp_path / "moved").rename(out / "model.safetensors")
    original = (out / "config.json").read_text()
    config = json.loads(original)
    del config["backbone"]["weights_hash"], config["sampler"]["steps"]
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="no backbone.weights_hash, sampler.steps"):
        inference.load(out)
    config = json.loads(original)
    config["conditioning"]["version"] = 99
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="conditioning modules of version 99"):
        inference.load(out)


def test_a_backbone_with_other_weights_and_the_same_config_is_refused(tmp_path):
    """The export was trained against the tiny backbone of seed 0; the published-layout tiny backbone of seed 1 has
    the same config and other weights: refused, both hashes named."""
    out = _fresh_export(tmp_path / "export")
    wan, clip = presets.save_tiny_pretrained(tmp_path / "other", seed=1)
    expected = json.loads((out / "config.json").read_text())["backbone"]["weights_hash"]
    with pytest.raises(ValueError, match="has weights sha256:[0-9a-f]{64}, the export was trained against") as err:
        inference.load(out, pretrained=str(wan), image_encoder=str(clip))
    assert expected in str(err.value) and "\n" not in str(err.value)


def test_an_export_of_another_format_version_is_refused_in_one_line_naming_it(tmp_path):
    """Format 1 (before the backbone's weights hash, the conditioning version and the sampler) and format 3 (the
    settings read back from the modules, not the configs the model was built from) are refused as an unknown format
    is, by both loaders, saying how to get one this package reads; so is one newer than this package."""
    out = _fresh_export(tmp_path / "export")
    config = json.loads((out / "config.json").read_text())
    for key in ("sampler", "conditioning"):
        del config[key]
    del config["backbone"]["weights_hash"]
    again = "; export its checkpoint again (python -m checkpoints.export)"
    for version, words in ((1, "format_version 1 is not the one this package reads ('xembody-export' version 4)"),
                           (2, "format_version 2 is not the one this package reads"),
                           (3, f"format_version 3 is not the one this package reads ('xembody-export' version 4)"
                               f"{again}"),
                           (5, "format_version 5 is newer than the one this package reads "
                               "('xembody-export' version 4)")):
        (out / "config.json").write_text(json.dumps(dict(config, format_version=version)))
        for load in (inference.load, load_exported):
            with pytest.raises(ValueError) as err:
                load(out)
            assert words in str(err.value) and "config.json" in str(err.value) and "\n" not in str(err.value)


def test_neutral_agent_words_reach_the_backbone_without_the_agent(pipe):
    """agent_words=neutral: the backbone reads the prompt with its agent phrase replaced. With closed injection
    z_task cannot show, so the edit equals one of the neutral prompt itself, bit for bit, and differs from keep."""
    clip, robot = _clip(0), _clip(1).embodiment_image
    args = dict(video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects, embodiment_image=robot,
                seed=3, steps=2)
    named = pipe.edit(prompt="a human hand handles the item on the table", agent_words="neutral", **args)
    neutral = pipe.edit(prompt="the agent handles the item on the table", agent_words="keep", **args)
    kept = pipe.edit(prompt="a human hand handles the item on the table", agent_words="keep", **args)
    assert np.array_equal(named, neutral) and not np.array_equal(named, kept)
    with pytest.raises(ValueError, match="agent_words: 'drop' is not one of keep, neutral"):
        pipe.settings.replace(agent_words="drop")


@pytest.mark.parametrize("size", [3, 4])
def test_a_tiny_embodiment_image_is_read_channels_last(pipe, size):
    """An embodiment image 3 or 4 pixels high is read channels-last (the CLIP processor would guess channels-first):
    a uniform red image of any size is the same picture once resized, so it gives the features of a large one."""
    red = np.zeros((size, size, 3), np.uint8)
    red[..., 0] = 255
    large = np.zeros((32, 32, 3), np.uint8)
    large[..., 0] = 255
    features = pipe.frozen.encode_image(torch.from_numpy(np.stack([red]))).float()
    assert torch.allclose(features, pipe.frozen.encode_image(torch.from_numpy(large[None])).float(), atol=1e-5)


def _wan_vace(scheduler_shift=3.0):
    parts = presets.tiny_components(seed=0)
    ref = WanVACEPipeline(tokenizer=parts["tokenizer"], text_encoder=parts["text_encoder"], vae=parts["vae"],
                          transformer=parts["transformer"],
                          scheduler=UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True,
                                                            flow_shift=scheduler_shift))
    ref.set_progress_bar_config(disable=True)
    return ref


def _wan_inputs(clip):
    video, mask = pixels(_batch(clip), device=torch.device("cpu"), dtype=torch.float32)
    return dict(prompt=clip.meta["prompt"], negative_prompt=WAN_NEGATIVE_PROMPT,
                video=conditioning_video(video, mask).permute(0, 2, 1, 3, 4),
                mask=mask.expand(-1, 3, -1, -1, -1).permute(0, 2, 1, 3, 4), height=32, width=32, num_frames=5,
                num_inference_steps=STEPS, max_sequence_length=16)


def _call_inputs(clips):
    return dict(video=[c.video for c in clips], mask=[c.mask for c in clips], motion=[c.motion for c in clips],
                objects=[c.objects for c in clips], prompt=[c.meta["prompt"] for c in clips])


def test_the_diffusers_style_call_equals_wan_vace_pipeline_per_clip_with_references_and_guidance(pipe):
    """A batch of 2 clips, guidance 5 with Wan's negative prompt, a reference image (24x32, VACE's subject input) and
    one generator per clip: each clip equals WanVACEPipeline called on it alone with its generator (which takes one
    video a call): latents to 1e-5, frames ("np", in [0, 1]) to 1e-5."""
    from PIL import Image

    clips, robot = [_clip(0), _clip(1)], _clip(2).embodiment_image
    reference = np.random.default_rng(0).integers(0, 255, (24, 32, 3), np.uint8)
    kw = dict(_call_inputs(clips), embodiment_image=robot, reference_images=[reference], num_inference_steps=STEPS,
              guidance_scale=5.0)
    ours = pipe(**kw, generator=[torch.Generator().manual_seed(s) for s in (3, 4)], output_type="latent").frames
    frames = pipe(**kw, generator=[torch.Generator().manual_seed(s) for s in (3, 4)]).frames
    assert ours.shape == (2, 16, 1 + 2, 4, 4) and frames.shape == (2, 5, 32, 32, 3) and frames.dtype == np.float32
    ref = _wan_vace()
    for i, (clip, seed) in enumerate(zip(clips, (3, 4))):
        args = dict(_wan_inputs(clip), guidance_scale=5.0, reference_images=[Image.fromarray(reference)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            theirs = ref(**args, generator=torch.Generator().manual_seed(seed), output_type="latent").frames
            video = ref(**args, generator=torch.Generator().manual_seed(seed), output_type="np").frames
        assert (theirs[0] - ours[i]).abs().max().item() <= 1e-5
        assert np.abs(video[0] - frames[i]).max() <= 1e-5


def test_the_call_takes_generators_latents_callbacks_output_types_and_resizes(pipe):
    clip, robot = _clip(0), _clip(1).embodiment_image
    kw = dict(video=clip.video, mask=clip.mask, motion=clip.motion, objects=clip.objects, prompt=clip.meta["prompt"],
              embodiment_image=robot, num_inference_steps=2, guidance_scale=1.0)
    one = pipe(**kw, generator=torch.Generator().manual_seed(0), output_type="latent").frames
    again = pipe(**kw, latents=torch.randn(one.shape, generator=torch.Generator().manual_seed(0)),
                 output_type="latent").frames
    assert torch.equal(one, again)  # a generator draws the latents diffusers' randn_tensor draws
    seen = []

    def on_step(p, i, t, tensors):
        seen.append((i, float(t), tuple(tensors["latents"].shape)))
        return {"latents": tensors["latents"] * 0} if i == 1 else {}

    zeroed = pipe(**kw, generator=torch.Generator().manual_seed(0), output_type="latent", callback_on_step_end=on_step)
    assert [s[0] for s in seen] == [0, 1] and zeroed.frames.abs().max() == 0
    many = pipe(**kw, num_videos_per_prompt=2, generator=torch.Generator().manual_seed(0), output_type="pt").frames
    assert many.shape == (2, 5, 3, 32, 32) and not torch.equal(many[0], many[1])
    pil = pipe(**kw, generator=torch.Generator().manual_seed(0), output_type="pil", return_dict=False)[0]
    assert len(pil) == 1 and len(pil[0]) == 5 and pil[0][0].size == (32, 32)
    # Sizes the model cannot take are rounded down (4k+1 frames, multiples of 16) and the clip resized to them.
    big = dict(kw, video=np.repeat(np.repeat(clip.video, 3, 1), 3, 2)[:, :70, :66], mask=np.ones((5, 70, 66), bool))
    out = pipe(**big, num_frames=6, generator=torch.Generator().manual_seed(0)).frames
    assert out.shape == (1, 5, 64, 64, 3)
    assert inference.pipeline.valid_size(83, 481, 850) == (81, 480, 848)
    for bad, words in ((dict(output_type="mp4"), "output_type"),
                       (dict(num_videos_per_prompt=0), "num_videos_per_prompt"),
                       (dict(callback_on_step_end_tensor_inputs=["prompt_embeds"]),
                        "callback_on_step_end_tensor_inputs"),
                       (dict(generator=[torch.Generator()] * 3), "3 generators for 1 videos")):
        with pytest.raises(ValueError, match=words):
            pipe(**kw, **bad)


def test_each_clip_of_a_batch_takes_its_own_target_image(pipe):
    clips = [_clip(0), _clip(1)]
    images = [_clip(2).embodiment_image, _clip(3).embodiment_image]
    kw = dict(_call_inputs(clips), num_inference_steps=2, guidance_scale=1.0, output_type="latent")
    gens = lambda: [torch.Generator().manual_seed(s) for s in (0, 1)]  # noqa: E731
    both = pipe(**kw, embodiment_image=images, generator=gens()).frames
    for i, image in enumerate(images):
        alone = pipe(**kw, embodiment_image=image, generator=gens()).frames
        assert (both[i] - alone[i]).abs().max() <= 1e-5
    with pytest.raises(ValueError, match="3 embodiment images for a batch of 2"):
        pipe(**dict(kw, embodiment_image=images + images[:1]), generator=gens())


def test_in_bf16_the_call_stays_within_bf16_noise_of_wan_vace_pipeline(export):
    """bf16 on the CPU, both pipelines cast alike (Wan's float32 modules kept, the VAE float32): measured here the
    latents differ by at most 0.065 (max |latent| 4.5) and the frames by 0.0027 in [0, 1], as far as either bf16
    run is from the float32 one (0.05-0.07): bf16's own noise (diffusers combines the guidance in bf16, this
    pipeline in float32). The bounds below are twice that and more."""
    from PIL import Image

    from diffusers import WanVACETransformer3DModel
    from model.frozen import cast_frozen

    pipe = inference.load(export, device="cpu", dtype=torch.bfloat16)
    clip, robot = _clip(0), _clip(2).embodiment_image
    reference = np.random.default_rng(0).integers(0, 255, (24, 32, 3), np.uint8)
    kw = dict(_call_inputs([clip]), embodiment_image=robot, reference_images=[reference], num_inference_steps=STEPS,
              guidance_scale=5.0)
    ours = pipe(**kw, generator=torch.Generator().manual_seed(3), output_type="latent").frames
    frames = pipe(**kw, generator=torch.Generator().manual_seed(3)).frames
    ref = _wan_vace()
    cast_frozen(ref.transformer, torch.bfloat16, keep=tuple(WanVACETransformer3DModel._keep_in_fp32_modules))
    cast_frozen(ref.text_encoder, torch.bfloat16)
    args = dict(_wan_inputs(clip), guidance_scale=5.0, reference_images=[Image.fromarray(reference)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        theirs = ref(**args, generator=torch.Generator().manual_seed(3), output_type="latent").frames
        video = ref(**args, generator=torch.Generator().manual_seed(3), output_type="np").frames
    assert (theirs.float() - ours).abs().max().item() <= 0.15
    assert np.abs(video - frames).max() <= 0.01


def test_vace_only_is_the_backbone_alone_whatever_the_adapter_learned(export):
    """The paper's VACE baseline: from a pipeline whose adapter has changed (as training changes it), `vace_only`
    samples as WanVACEPipeline on the same backbone with the target image as VACE's reference image."""
    from PIL import Image

    from inference.pipeline import vace_only

    pipe = inference.load(export)
    with torch.no_grad():
        for p in pipe.model.vace_blocks.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for attn in pipe.model.cond_attn:
            attn.gate.fill_(1.0)
    clip, robot = _clip(0), _clip(2).embodiment_image
    kw = dict(_call_inputs([clip]), embodiment_image=robot, reference_images=[robot], num_inference_steps=STEPS,
              guidance_scale=5.0, output_type="latent")
    trained = pipe(**kw, generator=torch.Generator().manual_seed(3)).frames
    baseline = vace_only(pipe)(**kw, generator=torch.Generator().manual_seed(3)).frames
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        theirs = _wan_vace()(**dict(_wan_inputs(clip), guidance_scale=5.0, reference_images=[Image.fromarray(robot)]),
                             generator=torch.Generator().manual_seed(3), output_type="latent").frames
    assert (theirs - baseline).abs().max().item() <= 1e-5 < (theirs - trained).abs().max().item()
    assert vace_only(pipe).model.backbone is pipe.model.backbone  # shared, not copied
