"""Whether a shard set fits what a command does with it: one table for every command that reads clips.

`CHECKS` is the table (docs/data.md, "What each command refuses"): per check, what is found, why it matters, the
fix, and per command whether it refuses the set (one line, exit 2, before anything is written or loaded) or
warns (one line on stderr, then goes on). The commands: data.inspect (`inspect`: its verdict is training's),
training (`train`, data/training_set.py, before a weight is read), inference.translate (`translate`),
evaluation.evaluate (`evaluate`) and inference.lerobot (`lerobot`). A command a check does not name does not
make it.

The override is the same everywhere, the check's name: `data.allow_departures=[NAME,...]` for training,
`--allow-departures NAME,...` for the other commands. A refusal the override names becomes a warning (said, not
silent).

The findings come from the provenance survey of the set's meta.json (data/provenance.py; data.inspect decodes the
masks themselves), except `clip_size`, which compares the clips a command edits with the clip size its export was
trained at (checkpoints/export.py `trained_clip`): a warning with the expected cost, a refusal past
`CLIP_SIZE_FACTOR` times the trained tokens.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

from core.cli import UserError
from core.clip_shape import PATCH, latent_shape
from data.provenance import EMPTY_MASK_COVERAGE, Survey

REFUSE, WARN = "refuse", "warn"
COMMANDS = ("inspect", "train", "translate", "evaluate", "lerobot")
# A clip of more than this many times the tokens the export was trained at is refused (the cost of sampling grows
# at least as fast as the tokens, attention with their square); a smaller difference is a warning.
CLIP_SIZE_FACTOR = 4.0


@dataclass(frozen=True)
class Check:
    found_when: str
    why: str
    fix: str
    verdicts: dict[str, str]  # command -> REFUSE | WARN; a command not named does not check it
    translated_only: tuple[str, ...] = ()  # commands that judge only the clips inference.translate wrote


_MASK_FIX = "python -m data.prepare (or data.trajectories) tracks the agent masks"
_ALL = dict.fromkeys(COMMANDS, REFUSE)
CHECKS: dict[str, Check] = {
    "all_ones_mask": Check(
        "a clip's agent mask is all ones (PH2D's ingest; a tracked mask over every pixel)",
        "the VACE context is all grey: the model generates the whole clip instead of redrawing the agent in a kept "
        "scene", _MASK_FIX, _ALL, translated_only=("lerobot",)),
    "empty_mask": Check(
        f"a clip's agent mask covers less than {EMPTY_MASK_COVERAGE:.1%} of its pixels (e.g. EgoDex's joint hull "
        "when the intrinsics put the hands out of view)",
        "there is no agent to redraw: the edit returns the source clip, and training learns nothing of the agent",
        f"{_MASK_FIX}; for EgoDex check the intrinsics and --camera-convention", _ALL, translated_only=("lerobot",)),
    "no_objects": Check(
        "a clip has no object trajectory (objects.npy is [F, 0, 9])",
        "the task encoder's object branch reads nothing",
        "python -m data.prepare (or data.trajectories) fills them",
        dict(inspect=REFUSE, train=REFUSE, translate=WARN, evaluate=WARN, lerobot=WARN)),
    "one_embodiment_image": Check(
        "every clip of an embodiment holds the same embodiment image",
        "z_emb is constant per embodiment: L_emb_contrast has no positive but copies of itself, and the embodiment "
        "probes read the image, not the clip",
        "give python -m data.prepare a --catalogue with several images per embodiment, or let it crop the tracked "
        "agent", dict(inspect=REFUSE, train=REFUSE, evaluate=WARN)),
    "clip_size": Check(
        "the clips are of another size or length than the export was trained at",
        "the model edits clips of the size it learnt; the cost of a clip grows at least with its tokens",
        "cut the clips to the trained size (--num-frames, --height, --width)",
        dict(translate=WARN, evaluate=WARN)),
}


def names_for(command: str) -> list[str]:
    """The checks `command` makes, in table order."""
    return [name for name, check in CHECKS.items() if command in check.verdicts]


@dataclass(frozen=True)
class Finding:
    text: str  # what was found, with counts
    severe: bool = False  # a warning refused anyway (clip_size past CLIP_SIZE_FACTOR)


def found(survey: Survey, command: str | None = None) -> dict[str, Finding]:
    """The checks the surveyed clips fail, {name: Finding}; for `command`, only the clips it judges (the LeRobot
    export judges masks only on the clips translate wrote: an untranslated clip's video is not an edit)."""
    out, clips = {}, survey.all()
    judged = [f for f in clips if f.translated] if command in CHECKS["all_ones_mask"].translated_only else clips
    ones = sum(f.mask_source == "all_ones" for f in judged)
    if ones:
        out["all_ones_mask"] = Finding(f"{ones} of {len(judged)} clips surveyed have an all-ones agent mask")
    empty = sum(f.empty_mask for f in judged)
    if empty:
        out["empty_mask"] = Finding(f"{empty} of {len(judged)} clips surveyed have an empty agent mask (coverage "
                                    f"< {EMPTY_MASK_COVERAGE:.1%})")
    none = sum(f.objects_source == "none" for f in clips)
    if none:
        out["no_objects"] = Finding(f"{none} of {len(clips)} clips surveyed have no object trajectory")
    single = sorted(e for e, group in survey.per_embodiment.items()
                    if len(group) > 1 and all(f.image is not None for f in group)
                    and len({f.image for f in group}) == 1)
    if single:
        counts = ", ".join(str(len(survey.per_embodiment[e])) for e in single)
        out["one_embodiment_image"] = Finding(f"{', '.join(single)}: one embodiment image for all {counts} clips "
                                              "surveyed")
    return out


def tokens(frames: int, height: int, width: int) -> int:
    """Video tokens of a clip: latent frames x (H/8/2) x (W/8/2)."""
    t, h, w = latent_shape(frames, height, width)
    return t * (h // PATCH) * (w // PATCH)


def clip_size(trained: dict | None, frames: int, height: int, width: int) -> dict[str, Finding]:
    """{"clip_size": Finding} when clips of frames x height x width are not the `trained` clip (the export's
    `trained_clip`: num_frames, height, width), with the expected cost; severe past CLIP_SIZE_FACTOR x the trained
    tokens. {} when they are, or when the export records no size."""
    if not trained:
        return {}
    want = (int(trained["num_frames"]), int(trained["height"]), int(trained["width"]))
    if (frames, height, width) == want:
        return {}
    n, n0 = tokens(frames, height, width), tokens(*want)
    ratio = n / n0
    times = f"{ratio:.0f}x" if ratio >= 10 else f"{ratio:.2g}x"
    cost = (f"{times} the tokens, so at least {times} the time a clip takes at the trained size (attention grows "
            "with their square)" if ratio > 1 else f"{times} the tokens of the trained size")
    severe = ratio > CLIP_SIZE_FACTOR
    refused = f"; more than {CLIP_SIZE_FACTOR:g}x the trained tokens is refused" if severe else ""
    return {"clip_size": Finding(
        f"clips of {frames} frames at {height}x{width} ({n:,} tokens), the export was trained at {want[0]} frames at "
        f"{want[1]}x{want[2]} ({n0:,} tokens): {cost}{refused}", severe=severe)}


def override(command: str, names) -> str:
    """How `command` is told to go on anyway with the checks `names`."""
    listed = ",".join(sorted(names))
    return f"data.allow_departures=[{listed}]" if command == "train" else f"--allow-departures {listed}"


@dataclass
class Verdict:
    """What `command` does with a set's findings: the refusals, and the warnings (a check the table warns about, or
    a refusal the override named)."""

    command: str
    refused: dict[str, Finding] = field(default_factory=dict)
    warned: dict[str, Finding] = field(default_factory=dict)
    allowed: tuple[str, ...] = ()

    def refusal(self, subject: str) -> str | None:
        """The one line of the refusal (None when nothing is refused): the first check, its reason, the fix and the
        override; the others after `also`."""
        if not self.refused:
            return None
        (name, first), *rest = self.refused.items()
        check = CHECKS[name]
        also = "".join(f"; also {n}: {f.text}" for n, f in rest)
        how, verb = ("set", "train on") if self.command == "train" else ("pass", "use")
        return (f"{subject}: {first.text}: {check.why}{also}; {check.fix}, or {how} "
                f"{override(self.command, {*self.allowed, *self.refused})} to {verb} it anyway")

    def enforce(self, subject: str, *, error: type[Exception] = UserError, say: bool = True) -> None:
        """Raise `error` with the refusal's one line, else print each warning on stderr (when `say`: rank 0)."""
        if self.refused:
            raise error(self.refusal(subject))
        for line in self.warnings(subject) if say else []:
            print(line, file=sys.stderr, flush=True)

    def warnings(self, subject: str) -> list[str]:
        """One line per warning."""
        lines = []
        for name, f in self.warned.items():
            how = (f"allowed by {override(self.command, [name])}" if name in self.allowed and
                   CHECKS[name].verdicts[self.command] == REFUSE else CHECKS[name].fix)
            lines.append(f"warning: {subject}: {name}: {f.text}: {CHECKS[name].why} ({how})")
        return lines


def judge(findings: dict[str, Finding], command: str, allowed=()) -> Verdict:
    """The table's verdict for `command` on `findings`, with the override `allowed` (check names)."""
    verdict = Verdict(command, allowed=tuple(allowed))
    for name, finding in findings.items():
        action = CHECKS[name].verdicts.get(command)
        if action is None:
            continue
        refuse = action == REFUSE or finding.severe
        (verdict.refused if refuse and name not in allowed else verdict.warned)[name] = finding
    return verdict


def parse_allowed(text: str | None, command: str) -> tuple[str, ...]:
    """--allow-departures NAME[,NAME]: the names, checked against what `command` checks (UserError naming the
    unknown one)."""
    if not text:
        return ()
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    known = names_for(command)
    for name in names:
        if name not in known:
            raise UserError(f"--allow-departures: {name!r} is not a check this command makes ({', '.join(known)})")
    return names


def allow_argument(parser, command: str) -> None:
    """The --allow-departures option of `command`'s parser."""
    parser.add_argument("--allow-departures", default=None, metavar="NAME[,NAME]",
                        help="go on with a set that fails these checks (data/fitness.py; docs/data.md, What each "
                             f"command refuses): {', '.join(names_for(command))}")


def report(survey: Survey) -> dict:
    """The survey's dict (Survey.to_dict) with the checks it fails: `departures` {name: what was found}."""
    return dict(survey.to_dict(), departures={n: f.text for n, f in found(survey).items()})


def report_lines(d: dict, command: str = "train", indent: str = "  ") -> list[str]:
    """The text of `report(...)`: the survey, then each check failed, with what `command` does about it."""
    lines = Survey.lines_of(d, indent)
    for name, text in d["departures"].items():
        action = CHECKS[name].verdicts.get(command)
        if action is None:
            continue
        does = (f"training refuses it unless data.allow_departures names {name}" if action == REFUSE and
                command in ("train", "inspect") else f"{command} {'refuses' if action == REFUSE else 'warns'}")
        lines.append(f"{indent}departure {name}: {text} ({does}; {CHECKS[name].fix})")
    return lines
