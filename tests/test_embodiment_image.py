"""Embodiment images after data.trajectories: the catalogue's, else a crop of the tracked agent
(data/embodiment_image.py)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from data.synthetic import world as synthetic
from data.embodiment_image import agent_box, box_crop, letterbox, load_catalogue
from data.schema import encode_sample
from data.shards import ShardSetWriter
from data.trajectories import main as trajectories_main
from data.trajectory.config import TrajectoryConfig
from data.trajectory.pipeline import ClipResult
from data.trajectory.run import REPORT, merge, save_result
from core.config_io import load_config
from tests.test_trajectory_pipeline import PERMISSIVE, models, samples_of  # noqa: F401 - the fixture

FRAMES, SIZE, IMAGE = 5, 48, 32


@pytest.fixture(scope="module")
def first_frame_shards(tmp_path_factory):
    """Synthetic clips (known agent) stored as an ingest without a located agent stores them: the first frame."""
    out = tmp_path_factory.mktemp("first-frame-shards")
    clips = [synthetic.render_clip(index=i, seed=0, frames=FRAMES, height=SIZE, width=SIZE, fps=15.0,
                                   image_size=IMAGE) for i in (0, 4, 9)]
    with ShardSetWriter(str(out), max_count=2) as shards:
        for clip in clips:
            meta = {**clip.meta, "embodiment_image_source": "first_frame"}
            shards.write(encode_sample(key=clip.key, video=clip.video, mask=np.ones_like(clip.mask),
                                       motion=clip.motion, objects=clip.objects,
                                       embodiment_image=letterbox(clip.video[0], IMAGE), meta=meta))
    return out, {c.key: c for c in clips}


def _bbox(mask):
    ys, xs = np.nonzero(mask)
    return [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]


def _inside(inner, outer):
    return outer[0] <= inner[0] and outer[1] <= inner[1] and inner[2] <= outer[2] and inner[3] <= outer[3]


def test_after_trajectories_the_image_is_a_crop_of_the_tracked_agent(first_frame_shards, tmp_path, capsys):
    shards, clips = first_frame_shards
    urls = sorted(str(p) for p in shards.glob("*.tar"))
    cfg = load_config(TrajectoryConfig, ["detection.model=x", "tracking.model=x", "depth.model=x"])
    for key, clip in clips.items():  # a tracker that finds the true agent: its box, the dilated mask
        save_result(tmp_path, urls[0], ClipResult(key=key, ok=True, objects=clip.objects, mask=clip.mask,
                                                  stats={"agent_box": agent_box(clip.agent_pixels)}), 0.0)
    report = merge(cfg, urls, tmp_path)
    assert report["embodiment_images"] == {"catalogue": 0, "agent_crop": 3, "first_frame": 0}
    kept = samples_of(tmp_path)
    assert len(kept) == 3
    for sample in kept:
        clip, meta = clips[sample["key"]], sample["meta"]
        assert meta["embodiment_image_source"] == "agent_crop"
        frame, box = meta["embodiment_image_box"]
        assert _inside(box, _bbox(clip.mask[frame]))  # inside the dilated agent mask ...
        assert box == _bbox(clip.agent_pixels[frame])  # ... tight around the agent it shows
        assert "tracked agents' bbox" in meta["derived"]["embodiment_image"]
        expected = box_crop(clip.video[frame], box, IMAGE)
        assert sample["embodiment_image"].shape == (IMAGE, IMAGE, 3)
        assert np.abs(sample["embodiment_image"].astype(int) - expected).mean() < 12  # mp4 round trip of the video


def test_after_trajectories_a_catalogued_embodiment_gets_the_catalogue_image(first_frame_shards, tmp_path):
    shards, clips = first_frame_shards
    urls = sorted(str(p) for p in shards.glob("*.tar"))
    cv2.imwrite(str(tmp_path / "hand.png"), np.full((20, 40, 3), (0, 0, 255), np.uint8))
    (tmp_path / "cat.yaml").write_text("embodiments:\n  human_hand: [{file: hand.png, provenance: red test image}]\n")
    catalogue = load_catalogue(str(tmp_path / "cat.yaml"))
    cfg = load_config(TrajectoryConfig, ["detection.model=x", "tracking.model=x", "depth.model=x"])
    out = tmp_path / "out"
    for key, clip in clips.items():
        save_result(out, urls[0], ClipResult(key=key, ok=True, objects=clip.objects, mask=clip.mask,
                                             stats={"agent_box": None}), 0.0)
    log = []
    report = merge(cfg, urls, out, catalogue=catalogue, log=type("L", (), {"write": lambda s, t: log.append(t)})())
    embodiments = {c.meta["embodiment"] for c in clips.values()}
    num_hand = sum(c.meta["embodiment"] == "human_hand" for c in clips.values())
    assert "human_hand" in embodiments and num_hand < len(clips)
    # No tracked agent and no entry: the input's first frame stays, counted and warned.
    assert report["embodiment_images"] == {"catalogue": num_hand, "agent_crop": 0, "first_frame": len(clips) - num_hand}
    assert any("warning: embodiment image: the clip's first frame" in line for line in log)
    red = letterbox(np.full((20, 40, 3), (255, 0, 0), np.uint8), IMAGE)
    for sample in samples_of(out):
        if sample["meta"]["embodiment"] == "human_hand":
            assert sample["meta"]["embodiment_image_source"] == "catalogue"
            assert np.array_equal(sample["embodiment_image"], red)
        else:
            assert sample["meta"]["embodiment_image_source"] == "first_frame"


def test_trajectories_refuses_a_required_catalogue_without_an_embodiment(first_frame_shards, tmp_path, capsys):
    shards, _ = first_frame_shards
    cv2.imwrite(str(tmp_path / "hand.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "cat.yaml").write_text("required: true\nembodiments:\n  human_hand: {file: hand.png, provenance: x}\n")
    args = ["--input", str(shards), "--out", str(tmp_path / "out"), "--catalogue", str(tmp_path / "cat.yaml"),
            "detection.model=x", "tracking.model=x", "depth.model=x", "--merge"]  # --merge: no model is resolved
    assert trajectories_main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "marked required and has no entry for embodiment 'gripper_grey'" in err, err
    (tmp_path / "cat.yaml").write_text("embodiments:\n  human_hand: {file: nothing.png, provenance: x}\n")
    assert trajectories_main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "image 'nothing.png' does not exist" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_trajectories_end_to_end_crops_inside_the_dilated_mask(models, first_frame_shards, tmp_path):  # noqa: F811
    shards, _ = first_frame_shards
    out = tmp_path / "out"
    code = trajectories_main(["--input", str(shards), "--out", str(out), *models, *PERMISSIVE])
    assert code == 0
    report = json.loads((out / REPORT).read_text())
    assert report["embodiment_images"]["agent_crop"] == report["counts"]["kept"] >= 1
    for sample in samples_of(out):
        frame, box = sample["meta"]["embodiment_image_box"]
        assert _inside(box, _bbox(sample["mask"][frame]))


# --- transparent and 16-bit images are converted explicitly and said, or refused -------------------------------


def _rgba16(path, alpha: int = 32768):
    """A 16-bit RGBA PNG: a red square (value 65535) on a transparent field, the square half opaque."""
    bgra = np.zeros((16, 16, 4), np.uint16)
    bgra[4:12, 4:12] = (0, 0, 65535, alpha)
    cv2.imwrite(str(path), bgra)
    return path


def test_alpha_is_composited_on_a_stated_background_and_16_bits_scaled_or_refused():
    from data.embodiment_image import to_rgb8

    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[0, 0] = (255, 0, 0, 128)
    rgba[1, 1] = (0, 0, 255, 255)
    rgb, note = to_rgb8(rgba)
    assert note == "alpha composited on white (255, 255, 255)"
    assert rgb[0, 0].tolist() == [255, 127, 127] and rgb[1, 1].tolist() == [0, 0, 255]
    assert rgb[0, 1].tolist() == [255] * 3
    assert to_rgb8(rgba, background="0,0,0")[0][0, 1].tolist() == [0, 0, 0]
    assert to_rgb8(np.full((2, 2, 3), 65535, np.uint16))[0].tolist() == np.full((2, 2, 3), 255).tolist()
    assert to_rgb8(np.full((2, 2, 4), 255, np.uint8))[1] is None  # opaque everywhere: nothing to say
    with pytest.raises(ValueError, match="has transparent pixels"):
        to_rgb8(rgba, background="none", what="robot.png")
    with pytest.raises(ValueError, match="robot.png: fully transparent"):
        to_rgb8(np.zeros((2, 2, 4), np.uint8), what="robot.png")


def test_the_catalogue_command_says_each_conversion_in_one_line_and_records_the_background(tmp_path, capsys):
    from data.catalogue import main as catalogue_main

    photos = tmp_path / "photos" / "robot"
    photos.mkdir(parents=True)
    _rgba16(photos / "a.png")
    cv2.imwrite(str(photos / "b.png"), np.full((8, 8, 3), 90, np.uint8))
    out = tmp_path / "c.yaml"
    assert catalogue_main(["--photos", str(tmp_path / "photos"), "--out", str(out), "--min-images", "2"]) == 0
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("embodiment image")]
    assert lines == [f"embodiment image {photos.resolve() / 'a.png'}: 16-bit, converted to 8 bits (value / 257), "
                     "alpha composited on white (255, 255, 255)"]
    catalogue = load_catalogue(str(out))
    assert catalogue.background == "white"
    image = catalogue.image(catalogue.images["robot"][0], 16)
    assert image[8, 8].tolist() == [255, 127, 127] and image[0, 0].tolist() == [255, 255, 255]  # alpha 128 of 255
    assert catalogue_main(["--photos", str(tmp_path / "photos"), "--out", str(tmp_path / "d.yaml"), "--min-images",
                           "2", "--background", "none"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "a.png: has transparent pixels" in line and not (tmp_path / "d.yaml").exists()


def test_translate_says_the_conversion_of_its_target_image_or_refuses_it(tmp_path, capsys):
    from inference.translate import main as translate_main
    from tests.helpers import translation_inputs

    s = translation_inputs(tmp_path, sampler=dict(steps=1, guidance_scale=1.0))
    robot = _rgba16(tmp_path / "robot16.png")
    args = ["--export", str(s["export"]), "--shards", str(s["shards"]), "--embodiment-image", str(robot),
            "--embodiment", "robot_x", "--no-progress"]
    assert translate_main([*args, "--out", str(tmp_path / "refused"), "--image-background", "none"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"error: --embodiment-image {robot}: has transparent pixels")
    assert not (tmp_path / "refused").exists()
    assert translate_main([*args, "--out", str(tmp_path / "out"), "--image-background", "black"]) == 0
    said = [x for x in capsys.readouterr().err.splitlines() if x.startswith("embodiment image")]
    assert said == [f"embodiment image {robot}: 16-bit, converted to 8 bits (value / 257), alpha composited on black "
                    "(0, 0, 0)"]
    from data.schema import decode_sample
    from data.tarindex import index_shard, read_sample

    first = decode_sample(read_sample(index_shard(str(sorted((tmp_path / "out").glob("*.tar"))[0])), 0))
    assert first["embodiment_image"][8, 8].tolist() == [128, 0, 0]
    assert first["embodiment_image"][0, 0].tolist() == [0] * 3
