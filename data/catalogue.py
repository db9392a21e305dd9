"""Write an embodiment image catalogue (data/embodiment_image.py) from a folder of photos, one subfolder each.

    python -m data.catalogue --photos DIR --out FILE [--min-images 3] [--required] [--provenance TEXT]
        [--background white]

DIR/<embodiment>/<photo>.{png,jpg,jpeg,webp,bmp}: the subfolder's name is the embodiment as the episodes name it
(PH2D: each episode's `embodiment` attribute, e.g. human_zed, h1_inspire; EgoDex: human). Every photo must
decode (a 16-bit photo is scaled to 8 bits, a transparent one composited on --background, written into the
catalogue as its `background`; each said in one line, data/embodiment_image.py); an embodiment with fewer than
--min-images photos is refused, naming it. The catalogue lists the photos
sorted by name, with paths relative to FILE and a provenance line per photo (--provenance, else the photo's path
under DIR: edit it to say where each came from). data.prepare / data.ingest / data.trajectories then give every
clip of an embodiment one of its photos, chosen from the clip's key (reproducible).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import yaml

from core.atomic import write_text
from core.cli import Parser, fail, refusing
from data.embodiment_image import (BACKGROUND_HELP, DEFAULT_BACKGROUND, CatalogueError, load_catalogue,
                                   parse_background, photo_note)

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


def build_catalogue(photos: Path, out: Path, *, min_images: int = 3, required: bool = False,
                    provenance: str | None = None, background=DEFAULT_BACKGROUND) -> tuple[dict, list[str]]:
    """The catalogue document for the photos under `photos` (CatalogueError naming the photo or embodiment at
    fault), written to `out` and read back through load_catalogue; returns ({embodiment: number of photos}, one
    line per photo converted on reading: 16 bits, alpha composited on `background`)."""
    if not photos.is_dir():
        raise CatalogueError(f"--photos {photos}: not a directory")
    try:
        parse_background(background)
    except ValueError as exc:
        raise CatalogueError(f"--background: {exc}") from None
    embodiments, counts = {}, {}
    base = out.resolve().parent
    for folder in sorted(p for p in photos.iterdir() if p.is_dir()):
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())
        for file in files:
            photo_note(file, background, where=f"--photos {photos}", unreadable=f"{file} does not decode as an image")
        if len(files) < min_images:
            raise CatalogueError(f"--photos {photos}: embodiment {folder.name!r} has {len(files)} photos in {folder}, "
                                 f"--min-images is {min_images}")
        embodiments[folder.name] = [
            {"file": os.path.relpath(file.resolve(), base),
             "provenance": provenance or f"photo {file.relative_to(photos).as_posix()}"} for file in files]
        counts[folder.name] = len(files)
    if not embodiments:
        raise CatalogueError(f"--photos {photos}: no subfolder of photos (expected DIR/<embodiment>/<photo>.png)")
    doc = {"required": required, "min_images": min_images, "background": background, "embodiments": embodiments}
    write_text(out, "# Embodiment image catalogue (data/embodiment_image.py), written by python -m data.catalogue\n"
               + yaml.safe_dump(doc, sort_keys=False))
    catalogue = load_catalogue(str(out))  # the file reads back as every command reads it
    return counts, catalogue.conversions()


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m data.catalogue", description=__doc__.split("\n\n")[0])
    parser.add_argument("--photos", required=True, type=Path, help="DIR/<embodiment>/<photo>: one folder each")
    parser.add_argument("--out", required=True, type=Path, help="the catalogue YAML to write")
    parser.add_argument("--min-images", type=int, default=3, help="photos each embodiment needs (default 3)")
    parser.add_argument("--required", action="store_true",
                        help="an embodiment met without an entry stops ingest (exit 2) instead of a crop")
    parser.add_argument("--provenance", default=None, help="the provenance of every photo (default: its path)")
    parser.add_argument("--background", default=DEFAULT_BACKGROUND, help=BACKGROUND_HELP + " (written as the "
                        "catalogue's 'background')")
    args = parser.parse_args(argv)
    if args.min_images < 1:
        return fail("--min-images: must be at least 1")
    try:
        counts, converted = build_catalogue(args.photos, args.out, min_images=args.min_images,
                                            required=args.required, provenance=args.provenance,
                                            background=args.background)
    except CatalogueError as exc:
        return fail(exc)
    for line in converted:
        print(line, file=sys.stderr)
    print(f"catalogue {args.out}: " + ", ".join(f"{name} {n} photos" for name, n in counts.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
