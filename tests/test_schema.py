"""Shard sample schema: encode -> decode round trip, deterministic bytes, and every corruption a SampleError."""

import io
import json

import numpy as np
import pytest

from data import schema
from data.schema import SampleError, check_key, decode_sample, encode_sample

FRAMES, HEIGHT, WIDTH = 5, 32, 48
URL = "shards/shard-000007.tar"


def _arrays(frames=FRAMES, height=HEIGHT, width=WIDTH, hands=2, objects=3):
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:height, 0:width]
    video = np.empty((frames, height, width, 3), np.uint8)
    for f in range(frames):  # smooth gradients that move a little per frame
        video[f, ..., 0] = 40 + 150 * x / width + 3 * f
        video[f, ..., 1] = 60 + 120 * y / height
        video[f, ..., 2] = 128 + 50 * np.sin((x + y + 2 * f) / 9.0)
    mask = np.zeros((frames, height, width), bool)
    for f in range(frames):
        mask[f, 8:24, 8 + 2 * f:24 + 2 * f] = True
    image = rng.integers(0, 256, size=(20, 16, 3), dtype=np.uint8)  # noise: PNG must be lossless
    return dict(
        video=video,
        mask=mask,
        motion=rng.normal(size=(frames, hands, schema.MOTION_DIM)).astype(np.float32),
        objects=rng.normal(size=(frames, objects, schema.OBJECT_DIM)).astype(np.float32),
        embodiment_image=image,
        meta={
            "prompt": "pick up the red box",
            "task": "lift",
            "embodiment": "gripper_grey",
            "fps": 15.0,
            "source": "test",
            "episode": "ep-0",
            "intrinsics": [[50.0, 0.0, 24.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]],
            "frame_indices": list(range(3, 3 + frames)),
            "extra": {"nested": [1, 2]},
        },
    )


@pytest.fixture(scope="module")
def good():
    """(input arrays, encoded sample as a webdataset reader would hand it over)."""
    arrays = _arrays()
    raw = encode_sample(key="ep-0/000003", **arrays)
    raw[schema.URL] = URL
    return arrays, raw


def _raw(good, **replace):
    """The good raw sample with some members' bytes replaced."""
    return {**good[1], **replace}


def _npy(array):
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _expect_error(raw, member, *words):
    with pytest.raises(SampleError) as info:
        decode_sample(raw)
    exc = info.value
    assert exc.member == member, str(exc)
    assert exc.key == "ep-0/000003" and exc.url == URL
    text = str(exc)
    assert member in text and "ep-0/000003" in text and URL in text
    for word in words:
        assert word in text, text
    return exc


# --- round trip --------------------------------------------------------------------------------


def test_encode_members(good):
    _, raw = good
    assert set(raw) == {schema.KEY, schema.URL, *schema.MEMBERS}
    assert raw[schema.KEY] == "ep-0/000003"
    for member in schema.MEMBERS:
        assert isinstance(raw[member], bytes) and raw[member]
    assert raw[schema.VIDEO][4:8] == b"ftyp"  # an mp4 container
    assert raw[schema.EMBODIMENT][:8] == b"\x89PNG\r\n\x1a\n"
    assert raw[schema.MOTION][:6] == b"\x93NUMPY"


def test_round_trip(good):
    arrays, raw = good
    out = decode_sample(raw)
    assert out["key"] == "ep-0/000003" and out["url"] == URL
    assert out["video"].dtype == np.uint8 and out["video"].shape == arrays["video"].shape
    error = np.abs(out["video"].astype(np.int16) - arrays["video"].astype(np.int16))
    assert error.mean() < 8, error.mean()
    assert out["mask"].dtype == bool
    np.testing.assert_array_equal(out["mask"], arrays["mask"])
    for name in ("motion", "objects"):
        assert out[name].dtype == np.float32
        np.testing.assert_array_equal(out[name], arrays[name])
    assert out["embodiment_image"].dtype == np.uint8
    np.testing.assert_array_equal(out["embodiment_image"], arrays["embodiment_image"])
    assert out["meta"] == arrays["meta"]


def test_round_trip_colour_order_is_rgb():
    arrays = _arrays()
    arrays["video"][:] = (220, 30, 30)  # pure red: BGR/RGB mix-ups would show as blue
    arrays["embodiment_image"][:] = (10, 200, 30)
    out = decode_sample(encode_sample(key="red", **arrays))
    assert np.abs(out["video"].mean(axis=(0, 1, 2)) - [220, 30, 30]).max() < 8
    np.testing.assert_array_equal(out["embodiment_image"][0, 0], [10, 200, 30])


def test_float64_motion_and_mask_as_01_floats():
    arrays = _arrays()
    arrays["motion"] = arrays["motion"].astype(np.float64)
    arrays["mask"] = arrays["mask"].astype(np.float32)
    out = decode_sample(encode_sample(key="k", **arrays))
    assert out["motion"].dtype == np.float32
    np.testing.assert_array_equal(out["motion"], arrays["motion"].astype(np.float32))
    np.testing.assert_array_equal(out["mask"], arrays["mask"] > 0.5)


def test_deterministic_bytes():
    first = encode_sample(key="same/000000", **_arrays())
    second = encode_sample(key="same/000000", **_arrays())
    assert first.keys() == second.keys()
    for member in first:
        assert first[member] == second[member], member


def test_meta_json_is_sorted_and_stable():
    arrays = _arrays()
    reordered = dict(reversed(list(arrays["meta"].items())))
    a = encode_sample(key="k", **arrays)[schema.META]
    b = encode_sample(key="k", **{**arrays, "meta": reordered})[schema.META]
    assert a == b
    assert json.loads(a) == arrays["meta"]


# --- encode-side checks ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(video=np.zeros((FRAMES, HEIGHT, WIDTH, 3), np.float32)), "uint8"),
        (dict(video=np.zeros((FRAMES, HEIGHT - 1, WIDTH, 3), np.uint8),
              mask=np.zeros((FRAMES, HEIGHT - 1, WIDTH), bool)), "even"),
        (dict(mask=np.zeros((FRAMES, HEIGHT, WIDTH - 2), bool)), schema.MASK),
        (dict(motion=np.zeros((FRAMES + 1, 2, 10), np.float32)), schema.MOTION),
        (dict(objects=np.zeros((FRAMES, 1, 10), np.float32)), schema.OBJECTS),
        (dict(motion=np.zeros((FRAMES, 0, 10), np.float32)), "no hands"),
    ],
)
def test_encode_rejects_inconsistent_arrays(change, words):
    with pytest.raises(ValueError, match=words.replace(".", r"\.")):
        encode_sample(key="k", **{**_arrays(), **change})


def test_encode_rejects_bad_key_and_image():
    with pytest.raises(ValueError, match="round-trip"):
        encode_sample(key="a.b", **_arrays())
    with pytest.raises(ValueError, match="embodiment image"):
        encode_sample(key="k", **{**_arrays(), "embodiment_image": np.zeros((8, 8), np.uint8)})


# --- decode-side corruptions -------------------------------------------------------------------


@pytest.mark.parametrize("member", schema.MEMBERS)
def test_missing_member(good, member):
    raw = dict(good[1])
    del raw[member]
    _expect_error(raw, member, "missing member")


@pytest.mark.parametrize("member", [schema.VIDEO, schema.MASK])
@pytest.mark.parametrize("corrupt", ["garbage", "truncated", "empty"])
def test_bad_mp4(good, member, corrupt):
    data = good[1][member]
    data = {"garbage": b"not an mp4 at all" * 50, "truncated": data[: len(data) // 2], "empty": b""}[corrupt]
    _expect_error(_raw(good, **{member: data}), member, "undecodable")


@pytest.mark.parametrize("member", [schema.MOTION, schema.OBJECTS])
@pytest.mark.parametrize("data", [b"garbage bytes, not npy", b"", "truncated"])
def test_bad_npy(good, member, data):
    if data == "truncated":
        data = good[1][member][:-7]
    _expect_error(_raw(good, **{member: data}), member, "npy")


def test_bad_png(good):
    _expect_error(_raw(good, **{schema.EMBODIMENT: b"\x89PNG garbage"}), schema.EMBODIMENT, "image")


@pytest.mark.parametrize(
    "member, array, words",
    [
        (schema.MOTION, np.zeros((FRAMES - 1, 2, 10), np.float32), "frames"),
        (schema.MOTION, np.zeros((FRAMES, 2, 9), np.float32), "10"),
        (schema.MOTION, np.zeros((FRAMES, 10), np.float32), "[F, n, 10]"),
        (schema.MOTION, np.zeros((FRAMES, 0, 10), np.float32), "no hands"),
        (schema.MOTION, np.zeros((FRAMES, 2, 10), np.int32), "float"),
        (schema.OBJECTS, np.zeros((FRAMES + 2, 3, 9), np.float32), "frames"),
        (schema.OBJECTS, np.zeros((FRAMES, 3, 10), np.float32), "9"),
    ],
)
def test_wrong_shaped_arrays(good, member, array, words):
    _expect_error(_raw(good, **{member: _npy(array)}), member, words)


@pytest.mark.parametrize("member", [schema.MOTION, schema.OBJECTS])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite(good, member, value):
    dim = schema.MOTION_DIM if member == schema.MOTION else schema.OBJECT_DIM
    array = np.zeros((FRAMES, 2, dim), np.float32)
    array[2, 1, 3] = value
    _expect_error(_raw(good, **{member: _npy(array)}), member, "finite")


@pytest.mark.parametrize("data", [b"{not json", b"\xff\xfe\x00", b""])
def test_bad_json(good, data):
    _expect_error(_raw(good, **{schema.META: data}), schema.META, "JSON")


def test_json_not_an_object(good):
    _expect_error(_raw(good, **{schema.META: b"[1, 2, 3]"}), schema.META, "JSON object")


@pytest.mark.parametrize("field", schema.META_FIELDS)
def test_missing_meta_field(good, field):
    meta = json.loads(good[1][schema.META])
    del meta[field]
    _expect_error(_raw(good, **{schema.META: json.dumps(meta).encode()}), schema.META, "missing fields", field)


def test_frame_indices_length_mismatch(good):
    meta = json.loads(good[1][schema.META])
    meta["frame_indices"] = [0, 1]
    _expect_error(_raw(good, **{schema.META: json.dumps(meta).encode()}), schema.META, "frame_indices")


def test_mask_frame_mismatch(good):
    other = encode_sample(key="x", **_arrays(frames=FRAMES + 1))
    _expect_error(_raw(good, **{schema.MASK: other[schema.MASK]}), schema.MASK, "does not match")


def test_error_without_url_or_key():
    exc = SampleError(url=None, key=None, member=None, problem="broken")
    assert "<unknown>" in str(exc) and "broken" in str(exc)
    with pytest.raises(SampleError, match="<unknown>"):
        decode_sample({})


# --- keys --------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["a.b", "", "../x", "__x", "x/..", "a//b", "./a", "dir/file.ext", "a/"])
def test_check_key_rejects(key):
    with pytest.raises(ValueError):
        check_key(key)


@pytest.mark.parametrize("key", ["abc", "episode-1/000003", "a.b/c", "s0_000001", "a/b/c"])
def test_check_key_accepts(key):
    check_key(key)
