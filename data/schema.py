"""The shard sample schema (docs/architecture.md, "The sample and the VACE context"): one WebDataset sample per clip.

`encode_sample` turns arrays into the bytes members `webdataset.TarWriter.write` stores;
`decode_sample` turns a raw sample read back by webdataset into checked numpy arrays, raising
`SampleError` (naming shard, key, member and the problem) so that a loader can skip and count
bad samples instead of crashing a run.

Videos are mp4 (`mp4v`, through OpenCV/FFmpeg). The codec is lossy and crops odd sizes, so
frame height and width must be even, and the mask is stored as 0/255 grey frames and
re-binarised at 0.5 on decode.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import warnings

import cv2
import numpy as np

KEY = "__key__"
URL = "__url__"
VIDEO = "video.mp4"
MASK = "mask.mp4"
MOTION = "motion.npy"
OBJECTS = "objects.npy"
EMBODIMENT = "embodiment.png"
META = "meta.json"
MEMBERS = (VIDEO, MASK, MOTION, OBJECTS, EMBODIMENT, META)
# A precomputed sample (python -m data.precompute): the frozen models' outputs for one fixed clip.
FEATURES = "features.safetensors"
FEATURE_NAMES = ("latents", "vace_context", "text_features", "text_mask", "image_features", "motion", "objects")

# Reading the luma plane of a mask (CAP_PROP_CONVERT_RGB off) makes OpenCV warn once per process that
# it treats yuv420p as one channel, which is what we want; keep its log to errors.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

MOTION_DIM = 10  # position 3, rotation 6-D 6, grip 1
OBJECT_DIM = 9  # position 3, rotation 6-D 6
META_FIELDS = ("prompt", "task", "embodiment", "fps", "source", "episode", "intrinsics", "frame_indices")


class SampleError(Exception):
    """A sample that cannot be used; `url`, `key` and `member` say where it is."""

    def __init__(self, *, url: str | None, key: str | None, member: str | None, problem: str):
        self.url, self.key, self.member, self.problem = url, key, member, problem
        super().__init__(f"shard {url or '<unknown>'}: key {key!r}: member {member or '-'}: {problem}")


def check_key(key: str) -> None:
    """Reject keys that do not survive a TarWriter -> WebDataset round trip.

    webdataset names members `<key>.<member>` and splits the file name back at the first dot after
    the last "/", so the last path component of a key must have no dot; "/" itself is fine (it
    becomes a directory inside the tar and is kept in the key on reading).
    """
    parts = key.split("/")
    if not key or key.startswith("__") or any(p in ("", ".", "..") for p in parts) or "." in parts[-1]:
        raise ValueError(f"key {key!r} does not round-trip through webdataset (empty part, '..', "
                         "leading '__' or a dot in its last component)")


def encode_sample(
    *,
    key: str,
    video: np.ndarray,
    mask: np.ndarray,
    motion: np.ndarray,
    objects: np.ndarray,
    embodiment_image: np.ndarray,
    meta: dict,
) -> dict:
    """Arrays -> {member: bytes} for `TarWriter.write`; deterministic bytes for identical input.

    video uint8 [F, H, W, 3] RGB, mask bool/0-1 [F, H, W], motion [F, hands, 10],
    objects [F, objects, 9], embodiment_image uint8 [h, w, 3] RGB, meta a JSON-able dict.
    """
    check_key(key)
    problem = _shape_problem(video=video, mask=mask, motion=motion, objects=objects, meta=meta)
    if problem:
        raise ValueError(f"key {key!r}: {problem[0]}: {problem[1]}")
    if video.dtype != np.uint8:
        raise ValueError(f"key {key!r}: video must be uint8, got {video.dtype}")
    if video.shape[1] % 2 or video.shape[2] % 2:
        raise ValueError(f"key {key!r}: mp4 needs even frame sizes, got {video.shape[1:3]}")
    fps = float(meta["fps"])
    return {
        KEY: key,
        VIDEO: _encode_mp4(video, fps=fps),
        MASK: encode_mask(mask, fps=fps),
        MOTION: encode_array(motion),
        OBJECTS: encode_array(objects),
        EMBODIMENT: encode_image(embodiment_image),
        META: json.dumps(meta, sort_keys=True).encode("utf-8"),
    }


def decode_sample(raw: dict) -> dict:
    """Raw webdataset sample (bytes per member) -> checked arrays, or `SampleError`.

    Returns key, url, video uint8 [F, H, W, 3] RGB, mask bool [F, H, W], motion float32
    [F, hands, 10], objects float32 [F, objects, 9], embodiment_image uint8 [h, w, 3] RGB, meta.
    """
    url, key = raw.get(URL), raw.get(KEY)

    def fail(member, problem):
        return SampleError(url=url, key=key, member=member, problem=problem)

    for member in MEMBERS:
        if member not in raw:
            raise fail(member, f"missing member (sample has {sorted(k for k in raw if not k.startswith('__'))})")
    try:
        meta = json.loads(bytes(raw[META]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise fail(META, f"undecodable JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise fail(META, f"expected a JSON object, got {type(meta).__name__}")
    missing = [f for f in META_FIELDS if f not in meta]
    if missing:
        raise fail(META, f"missing fields {missing}")
    video = _decode_mp4(raw[VIDEO])
    if video is None:
        raise fail(VIDEO, "undecodable video")
    mask = _decode_mp4(raw[MASK], grey=True)
    if mask is None:
        raise fail(MASK, "undecodable video")
    mask = mask > 127
    motion = _decode_npy(raw[MOTION])
    if motion is None:
        raise fail(MOTION, "unreadable .npy")
    objects = _decode_npy(raw[OBJECTS])
    if objects is None:
        raise fail(OBJECTS, "unreadable .npy")
    png = bytes(raw[EMBODIMENT])
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR) if png else None
    if image is None:
        raise fail(EMBODIMENT, "undecodable image")
    problem = _shape_problem(video=video, mask=mask, motion=motion, objects=objects, meta=meta)
    if problem:
        raise fail(*problem)
    return {
        "key": key,
        "url": url,
        "video": video,
        "mask": mask,
        "motion": motion.astype(np.float32, copy=False),
        "objects": objects.astype(np.float32, copy=False),
        "embodiment_image": np.ascontiguousarray(image[..., ::-1]),
        "meta": meta,
    }


def is_precomputed(raw: dict) -> bool:
    return FEATURES in raw


def encode_precomputed(*, key: str, features: dict, meta: dict) -> dict:
    """Frozen-model outputs of one clip (tensors named FEATURE_NAMES, no batch dim) -> member bytes."""
    from safetensors.torch import save

    check_key(key)
    missing = [n for n in FEATURE_NAMES if n not in features]
    if missing:
        raise ValueError(f"key {key!r}: features lack {missing}")
    tensors = {n: features[n].detach().cpu().contiguous() for n in FEATURE_NAMES}
    return {KEY: key, FEATURES: save(tensors), META: json.dumps(meta, sort_keys=True).encode("utf-8")}


_SAFETENSORS_DTYPES = {"BF16": "bfloat16", "F16": "float16", "F32": "float32", "F64": "float64", "BOOL": "bool",
                       "U8": "uint8", "I8": "int8", "I32": "int32", "I64": "int64"}


def _load_safetensors(data) -> dict:
    """safetensors bytes -> tensors that share `data`'s memory (bytes, bytearray or memoryview; no copy).

    The format: an 8-byte little-endian header length, a JSON header {name: {dtype, shape,
    data_offsets}}, then the tensor bytes. safetensors.torch.load would copy every tensor; at the paper's
    size that copy is a third of a precomputed sample's read time.
    """
    import torch

    view = memoryview(data)
    (n,) = np.frombuffer(view[:8], dtype="<u8")
    header = json.loads(bytes(view[8 : 8 + n]))
    base, out = 8 + int(n), {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        begin, end = info["data_offsets"]
        dtype = getattr(torch, _SAFETENSORS_DTYPES[info["dtype"]])
        count = int(np.prod(info["shape"])) if info["shape"] else 1
        if end - begin != count * torch.empty((), dtype=dtype).element_size() or base + end > len(view):
            raise ValueError(f"tensor {name}: byte range {begin}..{end} does not fit shape {info['shape']}")
        if count:
            with warnings.catch_warnings():  # a read-only buffer: the tensors are only read (collate copies)
                warnings.simplefilter("ignore", UserWarning)
                flat = torch.frombuffer(view, dtype=dtype, count=count, offset=base + begin)
        else:
            flat = torch.empty(0, dtype=dtype)
        out[name] = flat.reshape(info["shape"])
    return out


def decode_precomputed(raw: dict) -> dict:
    """Raw precomputed sample -> {key, url, features: {name: tensor}, meta}, or SampleError."""
    url, key = raw.get(URL), raw.get(KEY)
    for member in (FEATURES, META):
        if member not in raw:
            raise SampleError(url=url, key=key, member=member, problem="missing member")
    data = raw[FEATURES]
    try:
        features = _load_safetensors(data)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SampleError(url=url, key=key, member=FEATURES, problem=f"unreadable safetensors ({exc})") from None
    missing = [n for n in FEATURE_NAMES if n not in features]
    if missing:
        raise SampleError(url=url, key=key, member=FEATURES, problem=f"missing tensors {missing}")
    try:
        meta = json.loads(bytes(raw[META]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SampleError(url=url, key=key, member=META, problem=f"undecodable JSON ({exc})") from None
    if not isinstance(meta, dict) or "clip" not in meta:
        raise SampleError(url=url, key=key, member=META, problem="no 'clip' settings (not written by data.precompute)")
    return {"key": key, "url": url, "features": features, "meta": meta}


def _shape_problem(*, video, mask, motion, objects, meta) -> tuple[str, str] | None:
    """(member, what is wrong) for the first inconsistency between members, else None."""
    if video.ndim != 4 or video.shape[-1] != 3 or video.shape[0] == 0:
        return VIDEO, f"expected [F, H, W, 3] with F > 0, got {list(video.shape)}"
    frames, height, width = video.shape[:3]
    if mask.shape != (frames, height, width):
        return MASK, f"shape {list(mask.shape)} does not match video [F, H, W] = {[frames, height, width]}"
    for member, array, dim in ((MOTION, motion, MOTION_DIM), (OBJECTS, objects, OBJECT_DIM)):
        if array.ndim != 3 or array.shape[-1] != dim:
            return member, f"expected [F, n, {dim}], got {list(array.shape)}"
        if array.shape[0] != frames:
            return member, f"{array.shape[0]} frames, video has {frames}"
        if not np.issubdtype(array.dtype, np.floating) or not np.isfinite(array).all():
            return member, f"expected finite floats, got dtype {array.dtype}"
    if motion.shape[1] == 0:
        return MOTION, "no hands"
    indices = meta.get("frame_indices")
    if indices is not None and len(indices) != frames:
        return META, f"frame_indices has {len(indices)} entries, video has {frames} frames"
    return None


def _encode_mp4(frames: np.ndarray, *, fps: float) -> bytes:
    """uint8 [F, H, W, 3] RGB -> mp4v bytes, via a temporary file (OpenCV writes only to paths)."""
    height, width = frames.shape[1:3]
    with tempfile.TemporaryDirectory(prefix="xembody-mp4-") as tmp:
        path = os.path.join(tmp, "clip.mp4")
        writer = cv2.VideoWriter(path, cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not writer.isOpened():
            raise RuntimeError("OpenCV cannot open an mp4v writer (FFmpeg backend missing?)")
        for frame in frames:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
        writer.release()
        with open(path, "rb") as f:
            return f.read()


def _decode_mp4(data: bytes, *, grey: bool = False) -> np.ndarray | None:
    """mp4 bytes -> uint8 [F, H, W, 3] RGB (or [F, H, W] luma with `grey`), or None when nothing decodes.

    One decoder thread: loader workers are the parallelism, and FFmpeg's own threads only contend
    with them (on 2 cores a 480x832 mask decoded 4x slower with them). `grey` reads the luma plane
    straight from the decoder (no colour conversion), which is all a binary mask needs.
    """
    with tempfile.TemporaryDirectory(prefix="xembody-mp4-") as tmp:
        path = os.path.join(tmp, "clip.mp4")
        with open(path, "wb") as f:
            f.write(data)
        capture = cv2.VideoCapture(path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, 1])
        if grey:
            capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        frames = []
        while capture.isOpened():
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame)
        capture.release()
    if not frames:
        return None
    first = frames[0]
    if grey:
        if first.ndim == 3:  # a backend that converted anyway
            return np.stack([f[..., 1] for f in frames])
        return np.stack(frames)
    out = np.empty((len(frames), *first.shape), dtype=np.uint8)
    for i, frame in enumerate(frames):
        cv2.cvtColor(frame, cv2.COLOR_BGR2RGB, dst=out[i])
    return out


def encode_mask(mask: np.ndarray, *, fps: float) -> bytes:
    """A bool/0-1 [F, H, W] mask as the mask.mp4 member (0/255 grey frames; decode re-binarises at 0.5)."""
    frames = np.repeat((np.asarray(mask) > 0.5).astype(np.uint8)[..., None] * 255, 3, axis=-1)
    return _encode_mp4(frames, fps=fps)


def encode_array(array: np.ndarray) -> bytes:
    """An array as an .npy member (motion.npy, objects.npy)."""
    return _encode_npy(array)


def _encode_npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array, dtype=np.float32), allow_pickle=False)
    return buffer.getvalue()


def _decode_npy(data: bytes) -> np.ndarray | None:
    try:
        return np.load(io.BytesIO(bytes(data)), allow_pickle=False)
    except (ValueError, OSError, EOFError):
        return None


def _encode_png(image: np.ndarray) -> bytes:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"embodiment image must be uint8 [h, w, 3], got {image.dtype} {list(image.shape)}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def encode_image(image: np.ndarray) -> bytes:
    """uint8 [h, w, 3] RGB as the embodiment.png member."""
    return _encode_png(image)


def decode_image(data: bytes) -> np.ndarray | None:
    """embodiment.png bytes -> uint8 [h, w, 3] RGB, or None when they do not decode."""
    image = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR) if data else None
    return None if image is None else np.ascontiguousarray(image[..., ::-1])


# --- counterparts (data.synthetic --counterparts) ---------------------------------------------------
# The same clip rendered with another embodiment's look: extra members `counterpart.<embodiment>.mp4` (the
# video) and `counterpart.<embodiment>.mask.mp4` (that agent's dilated mask). decode_sample ignores them, so
# training reads such shards as any other; `decode_counterparts` reads them for the evaluation.
COUNTERPART_PREFIX = "counterpart."


def counterpart_members(embodiment: str) -> tuple[str, str]:
    """(video member, mask member) of the counterpart with `embodiment`'s look."""
    if not embodiment or "." in embodiment or "/" in embodiment:
        raise ValueError(f"embodiment {embodiment!r} cannot name a counterpart member (empty, '.' or '/')")
    return f"{COUNTERPART_PREFIX}{embodiment}.mp4", f"{COUNTERPART_PREFIX}{embodiment}.mask.mp4"


def encode_counterparts(counterparts: dict, *, fps: float) -> dict:
    """{embodiment: (video uint8 [F, H, W, 3] RGB, mask bool [F, H, W])} -> the extra members' bytes."""
    members = {}
    for embodiment, (video, mask) in counterparts.items():
        video_member, mask_member = counterpart_members(embodiment)
        members[video_member] = _encode_mp4(np.asarray(video, np.uint8), fps=fps)
        members[mask_member] = encode_mask(mask, fps=fps)
    return members


def decode_counterparts(raw: dict) -> dict:
    """A raw sample's counterparts: {embodiment: {"video": uint8 [F, H, W, 3], "mask": bool [F, H, W]}}
    ({} without any); SampleError for one that does not decode or has no mask."""
    out = {}
    for member in sorted(raw):
        if not member.startswith(COUNTERPART_PREFIX) or member.endswith(".mask.mp4") or not member.endswith(".mp4"):
            continue
        embodiment = member[len(COUNTERPART_PREFIX):-len(".mp4")]
        mask_member = counterpart_members(embodiment)[1]
        if mask_member not in raw:
            raise SampleError(url=raw.get(URL), key=raw.get(KEY), member=mask_member, problem="missing member")
        video, mask = _decode_mp4(raw[member]), _decode_mp4(raw[mask_member], grey=True)
        for name, frames in ((member, video), (mask_member, mask)):
            if frames is None:
                raise SampleError(url=raw.get(URL), key=raw.get(KEY), member=name, problem="undecodable video")
        out[embodiment] = {"video": video, "mask": mask > 127}
    return out
