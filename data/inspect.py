"""Check a shard set before training on it: read and decode every sample once, report what is there.

    python -m data.inspect DIR [--json OUT] [--num-frames N [--fps F]] [--workers W] [--allow-departures NAME,...]

DIR is anything `data.shards.list_shards` accepts (a directory of .tar files, a glob, a brace
pattern). Every local shard is indexed from its tar headers (data/tarindex.py) and each sample is
read and decoded with `data.schema.decode_sample`, exactly as training would see it (URLs and
`pipe:` shards are read sequentially instead). The report gives the shard and sample counts, the
counts per task, embodiment and (task, embodiment) pair, clip lengths, fps values, frame sizes,
hand and object counts, the members seen (extra members are not errors), every bad sample with
its shard, key and reason, and every damaged or unopenable shard with what stopped its index.

Samples without `video.mp4` but with other members (e.g. precomputed features) are not raw clips:
they are counted apart with their members, not decoded, and do not make the set bad.

With `--num-frames` (and optionally `--fps`; without it each sample's own fps, step 1) it also
lists the samples too short for such a training clip: one needs (num_frames - 1) * step + 1 frames
with step = round(source_fps / fps) (data/clips.py; a source fps that is not an integer multiple of
--fps cannot be sampled at all and is listed too).

The verdict is training's (data/stream.py): a set is OK when training would read it to the end, and every
problem found is listed either way. Training skips bad samples, the clips too short for its clip length and
the unread rest of a damaged shard, and stops when more than `data.max_bad_fraction` of the samples it met
were bad (after its first `min_samples_for_bad_check`); it refuses a set with no sample at all. So the set is
NOT OK when it holds no sample, or when its bad share over the whole set (bad samples, plus the samples the
clip check finds too short or at an unusable fps when asked) exceeds `--max-bad-fraction` (default: the
config's `data.max_bad_fraction`, 5%). It is NOT OK too when it fails a fitness check training refuses
(data/fitness.py: all-ones or empty agent masks, no object trajectories, one image per embodiment; the masks as
decoded here), unless `--allow-departures` names it as `data.allow_departures` would. With `--strict` any problem
makes it NOT OK (for a set meant to be pristine, such as one a converter just wrote).

Exit status (core/cli.py): 0 when the verdict is OK (problems, if any, listed above it); 2 when it is not (the
input is bad) and for usage errors (no shards match, ...), which print one line and no report.
`--json OUT` writes the same report as JSON (key names are stable; see `build_report`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from collections import Counter
from collections.abc import Iterable

from core.atomic import write_text
from core.cli import BAD_INPUT, Parser, fail, refusing
from core.config import DataConfig
from data.clips import frame_step
from data import fitness
from data.provenance import Survey, facts_of
from data.schema import EMBODIMENT, MEMBERS, META, VIDEO, SampleError, decode_sample
from data.tarindex import index_shard, is_local, iter_raw_samples, read_sample

REPORT_VERSION = 4  # 2: the verdict is training's (ok, verdict); 3: provenance; 4: the fitness checks in the verdict
MAX_BAD_FRACTION = DataConfig().max_bad_fraction  # training's default
EXACT_HISTOGRAM_MAX = 20  # up to this many distinct clip lengths the histogram has one bin per length
HISTOGRAM_BINS = 10


# --- per shard (runs in worker processes with --workers) ------------------------------------------


def _members(raw: dict) -> list[str]:
    return sorted(k for k in raw if not k.startswith("__"))


def _sample_record(raw: dict) -> dict:
    """The facts about one raw sample the report needs (no arrays): good, bad or not a raw clip."""
    key, members = raw.get("__key__"), _members(raw)
    if VIDEO not in raw and members:
        record = {"kind": "not_raw", "key": key, "members": members}
        try:
            meta = json.loads(bytes(raw[META]).decode("utf-8")) if META in raw else None
        except (UnicodeDecodeError, json.JSONDecodeError):
            meta = None
        if isinstance(meta, dict):
            record.update(task=_label(meta.get("task")), embodiment=_label(meta.get("embodiment")),
                          facts=facts_of(meta))
        return record
    try:
        sample = decode_sample(raw)
    except SampleError as exc:
        return {"kind": "bad", "key": key, "members": members, "member": exc.member, "problem": exc.problem,
                "reason": str(exc)}
    except Exception as exc:  # a decoder failing in a way the schema does not foresee is still a bad sample
        name = type(exc).__qualname__
        if type(exc).__module__ not in ("builtins", None):
            name = f"{type(exc).__module__}.{name}"
        problem = f"unexpected {name} while decoding: {' '.join(str(exc).split())}"
        return {"kind": "bad", "key": key, "members": members, "member": None, "problem": problem,
                "reason": str(SampleError(url=raw.get("__url__"), key=key, member=None, problem=problem))}
    meta, video = sample["meta"], sample["video"]
    return {
        "kind": "good",
        "key": key,
        "members": members,
        "task": _label(meta["task"]),
        "embodiment": _label(meta["embodiment"]),
        "source": _label(meta.get("source")),
        "fps": meta["fps"],
        "frames": int(video.shape[0]),
        "size": [int(video.shape[1]), int(video.shape[2])],
        "hands": int(sample["motion"].shape[1]),
        "objects": int(sample["objects"].shape[1]),
        "image_size": [int(sample["embodiment_image"].shape[0]), int(sample["embodiment_image"].shape[1])],
        "image_source": _label(meta.get("embodiment_image_source")) or "unrecorded",
        # as stored: the decoded mask's coverage, the objects' count, the image's own bytes
        "facts": facts_of(meta, image_png=raw.get(EMBODIMENT), mask=sample["mask"],
                          objects=int(sample["objects"].shape[1])),
    }


def _label(value) -> str | None:
    return None if value is None else str(value)


def inspect_shard(url: str) -> dict:
    """{shard, error, records}: every sample of one shard read and decoded once."""
    records: list[dict] = []
    error = None
    if is_local(url):
        index = index_shard(url)
        error = index.error
        try:
            with open(url, "rb") as f:
                for i in range(len(index)):
                    records.append(_sample_record(read_sample(index, i, f)))
        except OSError as exc:  # the file changed or vanished after indexing
            error = f"{error}; " if error else ""
            error += f"{type(exc).__name__} while reading: {exc}"
    else:
        errors: list = []
        for _, raw in iter_raw_samples(url, errors=errors):
            records.append(_sample_record(raw))
        if errors:
            error = "; ".join(message for _, message in errors)
    return {"shard": url, "error": error, "records": records}


# --- the report -------------------------------------------------------------------------------------


def _counts(values: Iterable) -> dict:
    """Counter -> dict sorted by key (stable JSON and text)."""
    return dict(sorted(Counter(values).items(), key=lambda kv: str(kv[0])))


def _fps_name(fps) -> str:
    try:
        return f"{float(fps):g}"
    except (TypeError, ValueError):
        return repr(fps)


def _histogram(lengths: list[int]) -> list[dict]:
    """[{lo, hi, count}] over clip lengths: one bin per length when there are few, else equal ranges."""
    if not lengths:
        return []
    distinct = sorted(set(lengths))
    if len(distinct) <= EXACT_HISTOGRAM_MAX:
        counts = Counter(lengths)
        return [{"lo": n, "hi": n, "count": counts[n]} for n in distinct]
    lo, hi = distinct[0], distinct[-1]
    width = -(-(hi - lo + 1) // HISTOGRAM_BINS)
    bins = [{"lo": lo + i * width, "hi": min(hi, lo + (i + 1) * width - 1), "count": 0}
            for i in range(HISTOGRAM_BINS) if lo + i * width <= hi]
    for n in lengths:
        bins[(n - lo) // width]["count"] += 1
    return bins


def _clip_check(good: list[tuple[str, dict]], num_frames: int, fps: float | None) -> dict:
    too_short, unusable_fps = [], []
    for shard, r in good:
        if fps is None:
            step = 1
        else:
            try:
                step = frame_step(float(r["fps"]), fps)
            except (TypeError, ValueError) as exc:
                unusable_fps.append({"shard": shard, "key": r["key"], "fps": r["fps"], "reason": str(exc)})
                continue
        needed = (num_frames - 1) * step + 1
        if r["frames"] < needed:
            too_short.append({"shard": shard, "key": r["key"], "frames": r["frames"], "fps": r["fps"],
                              "step": step, "needed": needed})
    return {"num_frames": num_frames, "fps": fps, "too_short": too_short, "unusable_fps": unusable_fps}


def _gather(shard_results: list[dict]) -> tuple:
    """`inspect_shard` results -> (per_shard rows, good [(shard, record)], bad rows, not_raw [(shard, record)],
    damaged rows, members seen, members of raw samples, key counts)."""
    per_shard, good, bad, not_raw, damaged, members, raw_members = [], [], [], [], [], Counter(), Counter()
    keys = Counter()
    for result in shard_results:
        shard, records = result["shard"], result["records"]
        kinds = Counter(r["kind"] for r in records)
        per_shard.append({"shard": shard, "samples": len(records), "good": kinds["good"], "bad": kinds["bad"],
                          "not_raw": kinds["not_raw"], "error": result["error"]})
        if result["error"]:
            damaged.append({"shard": shard, "error": result["error"], "samples": len(records)})
        for r in records:
            members.update(r["members"])
            if r["kind"] != "not_raw":
                raw_members.update(r["members"])
            keys[r["key"]] += 1
            if r["kind"] == "good":
                good.append((shard, r))
            elif r["kind"] == "bad":
                bad.append({"shard": shard, "key": r["key"], "member": r["member"], "problem": r["problem"],
                            "reason": r["reason"]})
            else:
                not_raw.append((shard, r))
    return per_shard, good, bad, not_raw, damaged, members, raw_members, keys


def _not_raw_summary(not_raw: list[tuple[str, dict]]) -> dict:
    return {
        "count": len(not_raw),
        "members": _counts(m for _, r in not_raw for m in r["members"]),
        "per_task": _counts(r["task"] for _, r in not_raw if r.get("task") is not None),
        "per_embodiment": _counts(r["embodiment"] for _, r in not_raw if r.get("embodiment") is not None),
        "samples": [{"shard": s, "key": r["key"], "members": r["members"]} for s, r in not_raw],
    }


def build_report(spec: str, shard_results: list[dict], *, num_frames: int | None = None,
                 fps: float | None = None, max_bad_fraction: float = MAX_BAD_FRACTION,
                 strict: bool = False, allowed: tuple[str, ...] = ()) -> dict:
    """The JSON-able report of `inspect_shard` results, in list order. Keys (stable):

    version, spec, ok (the verdict, see the module's doc), verdict {max_bad_fraction, strict, bad_fraction,
    problems, why, allowed_departures}, num_shards, num_samples (all samples read), num_good, num_bad, num_not_raw,
    num_damaged_shards; per_shard [{shard, samples, good, bad, not_raw, error}]; per_task,
    per_embodiment, per_pair ("task/embodiment", as in synthetic's manifest.json) and per_source,
    over good samples; label_ids {task: {name: id}, embodiment: {name: id}} (data.collate.label_id);
    frames {min, median, max, histogram [{lo, hi, count}]}; fps {"15": n}; frame_sizes {"HxW": n};
    embodiment_image_sizes {"HxW": n}; embodiment_image_sources {embodiment: {source: n}} (meta.embodiment_image_source:
    catalogue, agent_crop, first_frame, rendered; "unrecorded" for shards written before it); hands {"1": n};
    objects {"1": n}; members {member: samples holding it} over all samples read, extra_members (not in the raw
    schema) over the raw ones; not_raw
    {count, members, per_task, per_embodiment, samples [{shard, key, members}]}; duplicate_keys
    [{key, count}]; bad_samples [{shard, key, member, problem, reason}]; damaged_shards [{shard,
    error, samples}]; clip_check null, or {num_frames, fps, too_short [{shard, key, frames, fps,
    step, needed}], unusable_fps [{shard, key, fps, reason}]}; provenance (data/fitness.py `report`: per embodiment
    the stages, mask sources, coverage as decoded and empty masks, objects, image sources and different images; the
    departures: the fitness checks failed, which training refuses unless `allowed` names them).
    """
    from data.collate import label_id  # data.collate pulls in torch: only the main process needs it

    per_shard, good, bad, not_raw, damaged, members, raw_members, keys = _gather(shard_results)
    goods = [r for _, r in good]
    lengths = [r["frames"] for r in goods]
    tasks = _counts(r["task"] for r in goods)
    embodiments = _counts(r["embodiment"] for r in goods)
    report = {
        "version": REPORT_VERSION,
        "spec": spec,
        "ok": None,
        "verdict": None,
        "num_shards": len(per_shard),
        "num_samples": sum(s["samples"] for s in per_shard),
        "num_good": len(good),
        "num_bad": len(bad),
        "num_not_raw": len(not_raw),
        "num_damaged_shards": len(damaged),
        "per_shard": per_shard,
        "per_task": tasks,
        "per_embodiment": embodiments,
        "per_pair": _counts(f"{r['task']}/{r['embodiment']}" for r in goods),
        "per_source": _counts(str(r["source"]) for r in goods),
        "label_ids": {"task": {t: label_id(t) for t in tasks}, "embodiment": {e: label_id(e) for e in embodiments}},
        "frames": {
            "min": min(lengths) if lengths else None,
            "median": statistics.median(lengths) if lengths else None,
            "max": max(lengths) if lengths else None,
            "histogram": _histogram(lengths),
        },
        "fps": _counts(_fps_name(r["fps"]) for r in goods),
        "frame_sizes": _counts("{}x{}".format(*r["size"]) for r in goods),
        "embodiment_image_sizes": _counts("{}x{}".format(*r["image_size"]) for r in goods),
        "embodiment_image_sources": {e: _counts(r["image_source"] for r in goods if r["embodiment"] == e)
                                     for e in embodiments},
        "hands": _counts(str(r["hands"]) for r in goods),
        "objects": _counts(str(r["objects"]) for r in goods),
        "members": _counts(members.elements()),
        "extra_members": _counts(m for m in raw_members.elements() if m not in MEMBERS),
        "not_raw": _not_raw_summary(not_raw),
        "duplicate_keys": [{"key": k, "count": n} for k, n in sorted(keys.items(), key=lambda kv: str(kv[0])) if n > 1],
        "bad_samples": bad,
        "damaged_shards": damaged,
        "clip_check": None if num_frames is None else _clip_check(good, num_frames, fps),
        "provenance": fitness.report(_survey(good + not_raw)),
    }
    report["verdict"] = _verdict(report, max_bad_fraction=max_bad_fraction, strict=strict, allowed=allowed)
    report["ok"] = report["verdict"]["why"] is None
    return report


def _survey(records: list[tuple[str, dict]]) -> Survey:
    found = Survey(of=len(records))
    for _, r in records:
        if r.get("facts") is not None:
            found.add(r["facts"])
    return found


def _verdict(r: dict, *, max_bad_fraction: float, strict: bool, allowed: tuple[str, ...] = ()) -> dict:
    """Training's verdict on the set (the module's doc): why it is not OK (None when it is), the bad share it
    judged and whether any problem was found at all."""
    findings = {n: fitness.Finding(text) for n, text in r["provenance"]["departures"].items()}
    refused = fitness.judge(findings, "inspect", allowed).refusal("the set")
    check = r["clip_check"] or {"too_short": [], "unusable_fps": []}
    unusable = r["num_bad"] + len(check["too_short"]) + len(check["unusable_fps"])
    seen = r["num_bad"] + r["num_good"]
    share = unusable / seen if seen else 0.0
    problems = bool(unusable or r["num_damaged_shards"] or r["duplicate_keys"])
    why = None
    if not r["num_good"] and not r["num_not_raw"]:
        why = "no sample to train on (training refuses the set)"
    elif share > max_bad_fraction:
        why = (f"{unusable} of {seen} samples cannot be trained on ({share:.1%} > max_bad_fraction "
               f"{max_bad_fraction:.1%}): training would stop")
    elif refused:
        why = f"{refused} (training refuses it)"
    elif strict and problems:
        why = "problems found (--strict)"
    return {"max_bad_fraction": max_bad_fraction, "strict": strict, "bad_fraction": share, "problems": problems,
            "why": why, "allowed_departures": list(allowed)}


# --- text -------------------------------------------------------------------------------------------


def _table(counts: dict, indent: str = "  ") -> list[str]:
    if not counts:
        return [f"{indent}(none)"]
    width = max(len(str(k)) for k in counts)
    return [f"{indent}{str(k):<{width}}  {v}" for k, v in counts.items()]


def format_report(report: dict) -> str:
    r = report
    lines = [
        f"shard set {r['spec']}: {r['num_shards']} shards, {r['num_samples']} samples "
        f"({r['num_good']} good, {r['num_bad']} bad, {r['num_not_raw']} not raw clips), "
        f"{r['num_damaged_shards']} damaged shards",
        "",
        "samples per shard (good / bad / not raw):",
    ]
    width = max((len(s["shard"]) for s in r["per_shard"]), default=0)
    for s in r["per_shard"]:
        flag = "  DAMAGED" if s["error"] else ""
        lines.append(f"  {s['shard']:<{width}}  {s['samples']:>6}  ({s['good']} / {s['bad']} / {s['not_raw']}){flag}")
    lines += ["", "per task (good samples; label id):"]
    ids = r["label_ids"]
    lines += [f"{line}  (id {ids['task'][k]})" for line, k in zip(_table(r["per_task"]), r["per_task"])] or ["  (none)"]
    lines += ["", "per embodiment (good samples; label id):"]
    lines += [f"{line}  (id {ids['embodiment'][k]})"
              for line, k in zip(_table(r["per_embodiment"]), r["per_embodiment"])] or ["  (none)"]
    lines += ["", "per task/embodiment pair:", *_table(r["per_pair"])]
    lines += ["", "per source:", *_table(r["per_source"])]
    f = r["frames"]
    median = "None" if f["median"] is None else f"{f['median']:g}"
    lines += ["", f"clip length (frames): min {f['min']}, median {median}, max {f['max']}"]
    top = max((b["count"] for b in f["histogram"]), default=0)
    for b in f["histogram"]:
        name = str(b["lo"]) if b["lo"] == b["hi"] else f"{b['lo']}-{b['hi']}"
        bar = "#" * max(1, round(40 * b["count"] / top)) if b["count"] else ""
        lines.append(f"  {name:>11}  {b['count']:>6}  {bar}")
    lines += ["", "fps:", *_table(r["fps"])]
    lines += ["", "frame sizes (HxW):", *_table(r["frame_sizes"])]
    lines += ["", "embodiment image sizes (HxW):", *_table(r["embodiment_image_sizes"])]
    lines += ["", "embodiment images per embodiment, by how they were obtained "
                  "(first_frame: the scene, not the agent):"]
    sources = r["embodiment_image_sources"]
    lines += [f"  {e}: " + ", ".join(f"{k} {v}" for k, v in sources[e].items()) for e in sources] or ["  (none)"]
    lines += ["", *fitness.report_lines(r["provenance"], "inspect")]
    lines += ["", "hands per sample:", *_table(r["hands"])]
    lines += ["", "objects per sample:", *_table(r["objects"])]
    lines += ["", "members seen (samples holding each):", *_table(r["members"])]
    if r["extra_members"]:
        lines += ["extra members (not in the raw schema; not errors):", *_table(r["extra_members"])]
    nr = r["not_raw"]
    if nr["count"]:
        lines += ["", f"not raw clips (no {VIDEO}; not decoded, not errors): {nr['count']}", "  members:",
                  *_table(nr["members"], "    ")]
        if nr["per_task"]:
            lines += ["  per task (from meta.json):", *_table(nr["per_task"], "    ")]
        if nr["per_embodiment"]:
            lines += ["  per embodiment (from meta.json):", *_table(nr["per_embodiment"], "    ")]
    lines += _problem_lines(r)
    v = r["verdict"]
    if not r["ok"]:
        lines += ["", f"NOT OK: {v['why']}"]
    elif v["problems"]:
        lines += ["", f"OK for training, with the problems above: it skips them ({v['bad_fraction']:.1%} of the "
                      f"samples, at most max_bad_fraction {v['max_bad_fraction']:.1%}; --strict refuses any)"]
    else:
        lines += ["", "OK"]
    return "\n".join(lines)


def _problem_lines(r: dict) -> list[str]:
    """No sample at all, duplicate keys, bad samples, damaged shards and the clip check, where there are any."""
    lines = []
    if not r["num_good"] and not r["num_not_raw"]:
        lines += ["", f"NO SAMPLES: the {r['num_shards']} shards hold no sample to train on (training refuses "
                      "the set)"]
    if r["duplicate_keys"]:
        lines += ["", f"keys seen more than once: {len(r['duplicate_keys'])}"]
        lines += [f"  {d['key']} x{d['count']}" for d in r["duplicate_keys"]]
    if r["bad_samples"]:
        lines += ["", f"BAD SAMPLES: {len(r['bad_samples'])}"]
        lines += [f"  {b['reason']}" for b in r["bad_samples"]]
    if r["damaged_shards"]:
        lines += ["", f"DAMAGED SHARDS: {len(r['damaged_shards'])} (their complete samples before the damage are read)"]
        lines += [f"  {d['shard']}: {d['error']} ({d['samples']} samples before it)" for d in r["damaged_shards"]]
    c = r["clip_check"]
    if c is not None:
        at = f"{c['fps']:g} fps" if c["fps"] is not None else "each sample's own fps"
        lines += ["", f"clips of {c['num_frames']} frames at {at}: {len(c['too_short'])} samples too short"
                      + (f", {len(c['unusable_fps'])} at an unusable fps" if c["unusable_fps"] else "")]
        lines += [f"  shard {t['shard']}: key {t['key']!r}: {t['frames']} frames at {_fps_name(t['fps'])} fps, "
                  f"needs {t['needed']}" for t in c["too_short"]]
        lines += [f"  shard {t['shard']}: key {t['key']!r}: {t['reason']}" for t in c["unusable_fps"]]
    return lines


# --- command line -----------------------------------------------------------------------------------


def inspect_shards(shards: list[str], *, workers: int = 1, progress: bool = False) -> list[dict]:
    """`inspect_shard` over every shard, in list order (in `workers` processes when > 1)."""
    def note(i, result):
        if progress:
            print(f"[{i + 1}/{len(shards)}] {result['shard']}: {len(result['records'])} samples", file=sys.stderr)
        return result

    if workers <= 1 or len(shards) <= 1:
        return [note(i, inspect_shard(url)) for i, url in enumerate(shards)]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, len(shards)), mp_context=multiprocessing.get_context("spawn")) as pool:
        return [note(i, result) for i, result in enumerate(pool.map(inspect_shard, shards))]


def _parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m data.inspect", description=__doc__.split("\n\n")[0])
    parser.add_argument("shards", metavar="DIR", help="a directory of .tar shards, a glob or a brace pattern")
    parser.add_argument("--json", metavar="OUT", help="also write the report as JSON to OUT")
    parser.add_argument("--num-frames", type=int, metavar="N",
                        help="count samples too short for clips of this many frames")
    parser.add_argument("--fps", type=float, metavar="F",
                        help="at this frame rate (with --num-frames; default: each sample's own)")
    parser.add_argument("--workers", type=int, default=1, metavar="W",
                        help="shards read in parallel processes (default 1)")
    parser.add_argument("--max-bad-fraction", type=float, default=MAX_BAD_FRACTION, metavar="F",
                        help="the share of unusable samples training accepts (default: data.max_bad_fraction's, "
                             f"{MAX_BAD_FRACTION:g})")
    parser.add_argument("--strict", action="store_true", help="NOT OK on any problem, however few")
    fitness.allow_argument(parser, "inspect")
    return parser


@refusing()
def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2, message already printed)
        return int(exc.code or 0)

    if args.num_frames is not None and args.num_frames < 1:
        return fail(f"--num-frames must be positive, got {args.num_frames}")
    if args.fps is not None and args.num_frames is None:
        return fail("--fps needs --num-frames")
    if args.fps is not None and not args.fps > 0:
        return fail(f"--fps must be positive, got {args.fps:g}")
    if not 0 <= args.max_bad_fraction <= 1:
        return fail(f"--max-bad-fraction must be in [0, 1], got {args.max_bad_fraction:g}")
    if args.workers < 1:
        return fail(f"--workers must be positive, got {args.workers}")
    if args.json and not os.path.isdir(os.path.dirname(os.path.abspath(args.json))):
        return fail(f"--json {args.json}: its directory does not exist")
    try:
        allowed = fitness.parse_allowed(args.allow_departures, "inspect")
    except ValueError as exc:
        return fail(exc)
    from data.shards import list_shards

    try:
        shards = list_shards(args.shards)
    except FileNotFoundError as exc:
        return fail(str(exc))
    results = inspect_shards(shards, workers=args.workers, progress=sys.stderr.isatty())
    report = build_report(args.shards, results, num_frames=args.num_frames, fps=args.fps,
                          max_bad_fraction=args.max_bad_fraction, strict=args.strict, allowed=allowed)
    print(format_report(report))
    if args.json:
        write_text(args.json, json.dumps(report, indent=2) + "\n")  # through a symlink such as /dev/stdout
    return 0 if report["ok"] else BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
