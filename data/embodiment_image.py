"""How a clip's embodiment image (`embodiment.png`) is obtained: a catalogue, an agent crop, or the first frame.

The paper maps "a static end-effector image C" to z_emb. In order of preference a clip's image is

- `catalogue`: an image of its embodiment from an embodiment image catalogue (`load_catalogue`), the same
  for every clip of the embodiment (with several images, one chosen from the clip key: reproducible);
- `agent_crop`: a crop around the agent, from the agent mask (EgoDex's joint hull at ingest, the tracked
  agent after data.trajectories);
- `first_frame`: the clip's first frame, letterboxed: the scene and the task, not the agent. A last resort,
  counted and warned about by data.ingest and data.trajectories.

data.synthetic's clips hold `rendered` images: the agent alone on a plain background, rendered with the
clip's embodiment (like a catalogue image, so data.trajectories keeps them).

meta.embodiment_image_source names which one a sample holds; data.inspect counts them per embodiment.

Every image file is read by `load_image` (catalogues, and inference's --embodiment-image through
inference.read_image): grey, RGB and RGBA, 8 or 16 bits. A 16-bit image is scaled to 8 bits (value / 257), an
alpha channel is composited on a stated background (default white, the canvas VACE's reference images sit on; a
catalogue's `background`, a command's --image-background; `none` refuses transparent pixels), a fully transparent
image is refused; each conversion is said in one line (`embodiment image FILE: 16-bit, converted to 8 bits (value /
257), alpha composited on white (255, 255, 255)`) and, for a catalogue image, recorded in meta.derived.

A catalogue is a small YAML file; image paths are relative to it:

    required: false            # true: every embodiment met must have an entry (else exit 2)
    min_images: 3              # each embodiment needs at least this many images (default 1)
    background: white          # what a transparent image is composited on (white, black, grey, [R, G, B];
                               # none refuses one); default white
    embodiments:
      h1_inspire:
        - file: images/h1_inspire.png
          provenance: "photo of the Unitree H1's Inspire hand, lab camera, 2024-05-02"
        - file: images/h1_inspire_side.png
          provenance: "the same hand from the side, open"

Several images per embodiment serve the paper's L_emb_contrast, whose positives are different images of the same
agent (with one, z_emb is constant per embodiment and the trainer refuses the set: data/provenance.py).
`python -m data.catalogue --photos DIR --out FILE` writes a catalogue from a folder of photos, one subfolder per
embodiment.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from core.cli import UserError
from model.image_input import letterbox  # the one letterbox (also the CLIP encoder's); ingest imports it from here

SOURCES = ("catalogue", "agent_crop", "first_frame")  # what data.ingest and data.trajectories count
RENDERED = "rendered"  # data.synthetic
KEPT = ("catalogue", RENDERED)  # sources data.trajectories does not replace with a crop


# --- reading an image ------------------------------------------------------------------------------

BACKGROUNDS = {"white": (255, 255, 255), "black": (0, 0, 0), "grey": (128, 128, 128)}
DEFAULT_BACKGROUND = "white"  # the canvas VACE puts its reference images on (inference/pipeline.py)
BACKGROUND_HELP = ("what a transparent image is composited on: white (default), black, grey, R,G,B, or none to "
                   "refuse an image with transparent pixels")


def parse_background(value) -> tuple[int, int, int] | None:
    """'white' | 'black' | 'grey' | 'R,G,B' | [R, G, B] -> RGB, 'none' -> None (transparency refused); ValueError."""
    if isinstance(value, str) and value.strip().lower() in (*BACKGROUNDS, "none"):
        return BACKGROUNDS.get(value.strip().lower())
    parts = value.split(",") if isinstance(value, str) else value
    try:
        rgb = tuple(int(v) for v in parts)
    except (TypeError, ValueError):
        rgb = ()
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise UserError(f"background {value!r}: expected white, black, grey, none or R,G,B in 0-255")
    return rgb


def _background_name(rgb: tuple[int, int, int]) -> str:
    name = next((n for n, v in BACKGROUNDS.items() if v == rgb), None)
    return f"{name} {rgb}" if name else str(rgb)


def to_rgb8(image: np.ndarray, *, background=DEFAULT_BACKGROUND, what: str = "image") -> tuple[np.ndarray, str | None]:
    """An image as stored -- [H, W] grey, [H, W, 1|2|3|4] grey, grey+alpha, RGB or RGBA; uint8 or uint16 -- as uint8
    [H, W, 3] RGB, and what was converted (None: nothing), said in one phrase: 16 bits scaled to 8 (value / 257),
    an alpha channel composited on `background` (parse_background; none refuses transparent pixels). ValueError
    naming `what` for an image that cannot be used (fully transparent, another sample type)."""
    x, notes = np.asarray(image), []
    if x.dtype == np.uint16:
        x = np.round(x.astype(np.float32) / 257.0).astype(np.uint8)  # 65535 -> 255 exactly
        notes.append("16-bit, converted to 8 bits (value / 257)")
    elif x.dtype != np.uint8:
        raise UserError(f"{what}: samples of type {x.dtype}; expected 8- or 16-bit integers")
    if x.ndim == 2:
        x = x[..., None]
    if x.ndim != 3 or x.shape[-1] not in (1, 2, 3, 4):
        raise UserError(f"{what}: shape {list(np.asarray(image).shape)} is not an image")
    colour, alpha = (x[..., :-1], x[..., -1]) if x.shape[-1] in (2, 4) else (x, None)
    colour = np.repeat(colour, 3, axis=-1) if colour.shape[-1] == 1 else colour
    if alpha is not None and alpha.min() < 255:
        if alpha.max() == 0:
            raise UserError(f"{what}: fully transparent (its alpha channel is 0 everywhere): nothing to see")
        rgb = parse_background(background)
        if rgb is None:
            raise UserError(f"{what}: has transparent pixels (an alpha channel); give a background to composite it "
                             "on (white, black, grey or R,G,B)")
        a = alpha[..., None].astype(np.float32) / 255.0
        colour = np.round(colour * a + np.asarray(rgb, np.float32) * (1 - a)).astype(np.uint8)
        notes.append(f"alpha composited on {_background_name(rgb)}")
    return np.ascontiguousarray(colour), ", ".join(notes) or None


class NotAnImage(UserError):
    """A file that does not decode as an image."""


def load_image(path: str | Path, *, background=DEFAULT_BACKGROUND) -> tuple[np.ndarray, str | None]:
    """An image file -> (uint8 [H, W, 3] RGB, what was converted: `to_rgb8`); FileNotFoundError, or ValueError
    naming the file when it is not an image or cannot be used."""
    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise FileNotFoundError(f"{path}: no such image file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise NotAnImage(f"{path}: not an image (OpenCV cannot decode it)")
    if image.ndim == 3 and image.shape[-1] >= 3:  # OpenCV's BGR(A) -> RGB(A)
        image = image[..., [2, 1, 0, *range(3, image.shape[-1])]]
    return to_rgb8(image, background=background, what=str(path))


def photo_note(file: str | Path, background, *, where: str, unreadable: str) -> str | None:
    """What reading a catalogue photo converts (`load_image`'s note); CatalogueError `where: unreadable` for a
    file that does not decode, `where: why` for one that cannot be used (fully transparent, or transparent with
    background none)."""
    try:
        return load_image(file, background=background)[1]
    except NotAnImage:
        raise CatalogueError(f"{where}: {unreadable}") from None
    except ValueError as exc:
        raise CatalogueError(f"{where}: {exc}") from None


def conversion_line(what: str, note: str | None) -> str | None:
    """The one line a command prints for an image it converted (None when it converted nothing)."""
    return None if note is None else f"embodiment image {what}: {note}"




class CatalogueError(UserError):
    """A catalogue that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CatalogueImage:
    file: str  # absolute path
    provenance: str


@dataclass(frozen=True)
class Catalogue:
    path: str
    required: bool
    images: dict[str, tuple[CatalogueImage, ...]]  # embodiment -> images
    background: object = DEFAULT_BACKGROUND  # what a transparent image is composited on (parse_background)
    notes: dict[str, str] = field(default_factory=dict)  # file -> what reading it converted (to_rgb8)

    def conversions(self) -> list[str]:
        """One line per image that was converted on reading (16 bits, alpha), for the command to print."""
        return [conversion_line(file, note) for file, note in self.notes.items()]

    def choose(self, embodiment: str, key: str) -> CatalogueImage | None:
        """The embodiment's image for clip `key` (crc32 of the key picks among several), or None without an entry;
        CatalogueError for a required catalogue without the embodiment."""
        entries = self.images.get(embodiment)
        if not entries:
            if self.required:
                raise CatalogueError(self.missing(embodiment))
            return None
        return entries[zlib.crc32(key.encode("utf-8")) % len(entries)]

    def missing(self, embodiment: str) -> str:
        return (f"catalogue {self.path}: marked required and has no entry for embodiment {embodiment!r} "
                f"(has {sorted(self.images)})")

    def image(self, entry: CatalogueImage, size: int) -> np.ndarray:
        """uint8 [size, size, 3] RGB: the catalogue image (converted as `notes` says) letterboxed."""
        return letterbox(load_image(entry.file, background=self.background)[0], size)


def load_catalogue(path: str) -> Catalogue:
    """Read and check a catalogue (see the module docstring): every file exists and decodes as an image."""
    where = f"catalogue {path}"
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise CatalogueError(f"{where}: cannot read it ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise CatalogueError(f"{where}: not YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("embodiments"), dict):
        raise CatalogueError(f"{where}: expected a mapping with 'embodiments: {{name: [{{file, provenance}}]}}'")
    unknown = sorted(set(doc) - {"required", "min_images", "background", "embodiments"})
    if unknown:
        raise CatalogueError(f"{where}: unknown keys {unknown} (expected 'required', 'min_images', 'background' and "
                             "'embodiments')")
    background = doc.get("background", DEFAULT_BACKGROUND)
    try:
        parse_background(background)
    except ValueError as exc:
        raise CatalogueError(f"{where}: 'background': {exc}") from None
    required = doc.get("required", False)
    if not isinstance(required, bool):
        raise CatalogueError(f"{where}: 'required' must be true or false, got {required!r}")
    min_images = doc.get("min_images", 1)
    if isinstance(min_images, bool) or not isinstance(min_images, int) or min_images < 1:
        raise CatalogueError(f"{where}: 'min_images' must be a whole number >= 1, got {min_images!r}")
    base = os.path.dirname(os.path.abspath(path))
    images, notes = {}, {}
    for name, entries in doc["embodiments"].items():
        if isinstance(entries, dict):
            entries = [entries]
        if not isinstance(entries, list) or not entries:
            raise CatalogueError(f"{where}: embodiment {name!r}: expected a list of {{file, provenance}}")
        checked = []
        for entry in entries:
            if not isinstance(entry, dict) or not isinstance(entry.get("file"), str) or not entry["file"]:
                raise CatalogueError(f"{where}: embodiment {name!r}: an entry without 'file' ({entry!r})")
            provenance = entry.get("provenance")
            if not isinstance(provenance, str) or not provenance.strip():
                raise CatalogueError(f"{where}: embodiment {name!r}: image {entry['file']!r} has no 'provenance'")
            file = os.path.join(base, os.path.expanduser(entry["file"]))
            if not os.path.isfile(file):
                raise CatalogueError(f"{where}: embodiment {name!r}: image {entry['file']!r} does not exist ({file})")
            note = photo_note(file, background, where=f"{where}: embodiment {name!r}",
                              unreadable=f"{entry['file']!r} is not an image")
            if note is not None:
                notes[file] = note
            checked.append(CatalogueImage(file=file, provenance=provenance.strip()))
        if len(checked) < min_images:
            raise CatalogueError(f"{where}: embodiment {name!r} has {len(checked)} image{'s' * (len(checked) != 1)}, "
                                 f"min_images is {min_images}")
        images[str(name)] = tuple(checked)
    return Catalogue(path=path, required=required, images=images, background=background, notes=notes)


def catalogue_note(catalogue: Catalogue, entry: CatalogueImage) -> str:
    """meta.derived.embodiment_image for a catalogue image (with what reading it converted)."""
    converted = catalogue.notes.get(entry.file)
    return (f"catalogue {catalogue.path}: {entry.file}, " + (f"{converted}, " if converted else "")
            + f"letterboxed ({entry.provenance})")


# --- crops ----------------------------------------------------------------------------------------


def square_crop(image: np.ndarray, region: np.ndarray, size: int, *, pad: float = 1.15) -> np.ndarray:
    """A square around the True pixels of `region` (side = pad x the longer bbox side), size x size."""
    ys, xs = np.nonzero(region)
    cy, cx = (ys.min() + ys.max() + 1) / 2, (xs.min() + xs.max() + 1) / 2
    half = max(4.0, pad * max(ys.max() - ys.min() + 1, xs.max() - xs.min() + 1) / 2)
    top, left = int(np.floor(cy - half)), int(np.floor(cx - half))
    side = int(np.ceil(2 * half))
    h, w = image.shape[:2]
    border = max(0, -top, -left, top + side - h, left + side - w)
    padded = cv2.copyMakeBorder(image, border, border, border, border, cv2.BORDER_REPLICATE) if border else image
    crop = padded[top + border:top + border + side, left + border:left + border + side]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def agent_box(agent: np.ndarray) -> tuple[int, list[int]] | None:
    """bool [F, H, W] agent pixels -> (the frame where the agent is largest, its bbox [x0, y0, x1, y1] with
    x1, y1 exclusive), or None when no frame shows the agent."""
    area = np.asarray(agent, bool).reshape(len(agent), -1).sum(1)
    if not area.any():
        return None
    frame = int(np.argmax(area))
    ys, xs = np.nonzero(agent[frame])
    return frame, [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1]


def box_crop(image: np.ndarray, box: list[int], size: int) -> np.ndarray:
    """The pixels of box [x0, y0, x1, y1] (nothing outside it), letterboxed to size x size."""
    x0, y0, x1, y1 = box
    return letterbox(np.ascontiguousarray(image[y0:y1, x0:x1]), size)
