"""Write the synthetic world as training shards.

    python -m data.synthetic --out DIR --num-clips 48 --seed 0 [--prompts generic] [--counterparts]

The clips are drawn by data/synthetic/world.py and written by data/synthetic/shards.py."""

from __future__ import annotations

import sys

from core.cli import Parser, refusing
from core.config_io import AT_LEAST_1, POSITIVE, SEED
from core.outputs import OutputError
from data.synthetic.shards import write_dataset
from data.synthetic.world import EMBODIMENT_NAMES, PROMPT_MODES, embodiment_set


@refusing(interrupted_say="the clips written so far are removed by the next call into --out")
def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m data.synthetic", description=__doc__.split("\n\n")[0])
    count = AT_LEAST_1.arg(int)
    parser.add_argument("--out", required=True)
    parser.add_argument("--num-clips", type=count, required=True)
    parser.add_argument("--seed", type=SEED.arg(int), required=True)
    parser.add_argument("--frames", type=count, default=17)
    parser.add_argument("--height", type=count, default=64)
    parser.add_argument("--width", type=count, default=64)
    parser.add_argument("--fps", type=POSITIVE.arg(float), default=15.0)
    parser.add_argument("--image-size", type=count, default=64)
    parser.add_argument("--clips-per-shard", type=count, default=16)
    parser.add_argument("--prompts", choices=PROMPT_MODES, default="named",
                        help="named: the prompt names the task; generic: a task-free phrasing "
                             "(the task only in the trajectories); "
                             "agent: that phrasing said of the clip's agent ('a human hand handles ...')")
    parser.add_argument("--embodiments", default=None, metavar="A,B",
                        help="a subset of the embodiments, comma-separated "
                             f"(default all: {','.join(EMBODIMENT_NAMES)})")
    parser.add_argument("--counterparts", action="store_true",
                        help="also store each clip drawn with every other embodiment's look (same trajectories, "
                             "background, lighting): counterpart.<embodiment>.mp4 and .mask.mp4, the ground truth "
                             "of a transfer")
    args = parser.parse_args(argv)
    if args.height % 2 or args.width % 2:
        parser.error(f"--height and --width must be even (mp4), got {args.height}x{args.width}")
    embodiments = (None if args.embodiments is None
                   else tuple(n.strip() for n in args.embodiments.split(",") if n.strip()))
    try:
        chosen = embodiment_set(embodiments)
    except ValueError as exc:
        parser.error(f"--embodiments {args.embodiments!r}: {exc}")
    if args.counterparts and len(chosen) < 2:
        parser.error(f"--counterparts needs at least two embodiments, --embodiments gives {len(chosen)} "
                     f"({', '.join(e.name for e in chosen)})")
    try:
        manifest = write_dataset(out=args.out, num_clips=args.num_clips, seed=args.seed, frames=args.frames,
                                 height=args.height, width=args.width, fps=args.fps, image_size=args.image_size,
                                 clips_per_shard=args.clips_per_shard, prompts=args.prompts, embodiments=embodiments,
                                 counterparts=args.counterparts)
    except OutputError as exc:
        parser.error(f"--out {exc}")
    print(f"wrote {manifest['counts']['clips']} clips in {manifest['counts']['shards']} shards to {args.out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
