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

A catalogue is a small YAML file; image paths are relative to it:

    required: false            # true: every embodiment met must have an entry (else exit 2)
    min_images: 3              # each embodiment needs at least this many images (default 1)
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
from dataclasses import dataclass

import cv2
import numpy as np
import yaml

from model.image_input import letterbox  # the one letterbox (also the CLIP encoder's); ingest imports it from here

SOURCES = ("catalogue", "agent_crop", "first_frame")  # what data.ingest and data.trajectories count
RENDERED = "rendered"  # data.synthetic
KEPT = ("catalogue", RENDERED)  # sources data.trajectories does not replace with a crop


class CatalogueError(ValueError):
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
        """uint8 [size, size, 3] RGB: the catalogue image letterboxed."""
        return letterbox(read_rgb(entry.file), size)


def read_rgb(path: str) -> np.ndarray | None:
    """An image file -> uint8 [H, W, 3] RGB, or None when it is not a readable image."""
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    return None if image is None else np.ascontiguousarray(image[..., ::-1])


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
    unknown = sorted(set(doc) - {"required", "min_images", "embodiments"})
    if unknown:
        raise CatalogueError(f"{where}: unknown keys {unknown} (expected 'required', 'min_images' and 'embodiments')")
    required = doc.get("required", False)
    if not isinstance(required, bool):
        raise CatalogueError(f"{where}: 'required' must be true or false, got {required!r}")
    min_images = doc.get("min_images", 1)
    if isinstance(min_images, bool) or not isinstance(min_images, int) or min_images < 1:
        raise CatalogueError(f"{where}: 'min_images' must be a whole number >= 1, got {min_images!r}")
    base = os.path.dirname(os.path.abspath(path))
    images = {}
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
            if read_rgb(file) is None:
                raise CatalogueError(f"{where}: embodiment {name!r}: {entry['file']!r} is not an image")
            checked.append(CatalogueImage(file=file, provenance=provenance.strip()))
        if len(checked) < min_images:
            raise CatalogueError(f"{where}: embodiment {name!r} has {len(checked)} image{'s' * (len(checked) != 1)}, "
                                 f"min_images is {min_images}")
        images[str(name)] = tuple(checked)
    return Catalogue(path=path, required=required, images=images)


def catalogue_note(catalogue: Catalogue, entry: CatalogueImage) -> str:
    """meta.derived.embodiment_image for a catalogue image."""
    return f"catalogue {catalogue.path}: {entry.file}, letterboxed ({entry.provenance})"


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
