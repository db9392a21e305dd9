"""The method's claims held against the benchmark's cells: `python -m bench.ablations --check [FILE]`.

A claims file (bench/claims.yaml) lists claims, each a difference of two variants' cells at one step count, with
the margin it must reach on a seed and the share of each seed group's seeds it must hold on. A claim whose
variants or step count the run leaves out is reported as not run (it neither holds nor fails); a file none of
whose claims the run measures is refused.
"""

from __future__ import annotations

from datetime import date
from pathlib import Path

import yaml

from bench.provenance import commit, machine
from bench.report import COLUMNS, value

CLAIM_KEYS = {"name", "cell", "step", "a", "b", "margin", "share"}


def load(path: str | Path, spec) -> list[dict]:
    """The claims of a claims file, each validated against `spec` (ValueError naming the file and the claim)."""
    try:
        claims = yaml.safe_load(Path(path).read_text(encoding="utf-8"))["claims"]
    except (OSError, yaml.YAMLError, TypeError, KeyError) as e:
        raise ValueError(f"--check: {path} is not a readable claims file ({type(e).__name__}: {e})") from None
    known = spec.catalogue.variants
    for i, claim in enumerate(claims):
        where = f"--check: {path}, claim {i + 1}"
        if not isinstance(claim, dict) or set(claim) != CLAIM_KEYS:
            raise ValueError(f"{where}: needs exactly the keys {', '.join(sorted(CLAIM_KEYS))}")
        if claim["cell"] not in COLUMNS:
            raise ValueError(f"{where}: cell {claim['cell']!r} is not one of {', '.join(COLUMNS)}")
        for side in ("a", "b"):
            if claim[side] not in known:
                raise ValueError(f"{where}: variant {claim[side]!r} is not one of {', '.join(known)}")
        if not isinstance(claim["step"], int) or claim["step"] < 1:
            raise ValueError(f"{where}: step {claim['step']!r} is not a positive step count")
        if not 0 < float(claim["share"]) <= 1:
            raise ValueError(f"{where}: share {claim['share']} is not in (0, 1]")
        missing = [claim[side] for side in ("a", "b") if claim[side] not in spec.slugs]
        reasons = ([f"variant {', '.join(missing)} not among --variants"] if missing else []) + (
            [f"step {claim['step']} not among --steps"] if claim["step"] not in spec.steps else [])
        claim["not_run"] = "; ".join(reasons) or None
    if claims and all(c["not_run"] for c in claims):
        raise ValueError(f"--check: {path}: this run measures none of its claims (--variants {','.join(spec.slugs)}, "
                         f"--steps {','.join(map(str, spec.steps))}; claim 1: {claims[0]['not_run']})")
    return claims


def check(results: dict[int, dict], claims: list[dict], groups: dict[str, tuple[int, ...]]) -> list[dict]:
    """Per claim and seed group: the margin on each seed (cell(a) - cell(b)), the seeds it holds on, the verdict."""
    out = []
    for claim in claims:
        if claim.get("not_run"):
            out.append(dict(claim=claim, group="all", diffs={}, held=[], measured=[], holds=None))
            continue
        for group, seeds in groups.items():
            if not seeds:
                continue
            diffs = {}
            for seed in seeds:
                a = value(results, seed, claim["a"], claim["step"], claim["cell"]) if seed in results else None
                b = value(results, seed, claim["b"], claim["step"], claim["cell"]) if seed in results else None
                diffs[seed] = None if a is None or b is None else a - b
            held = [s for s, d in diffs.items() if d is not None and d >= claim["margin"]]
            measured = [s for s, d in diffs.items() if d is not None]
            holds = bool(measured) and len(held) >= claim["share"] * len(seeds)
            out.append(dict(claim=claim, group=group, diffs=diffs, held=held, measured=measured, holds=holds))
    return out


def report(verdicts: list[dict], *, command: str, note: str, labels: dict[str, str]) -> str:
    """The dated report of a check: command, machine, date, commit, then a line per claim and seed group."""
    lines = [f"# Claims on the synthetic benchmark, {date.today().isoformat()}", "",
             f"- command: `{command}`", f"- machine: {machine()}", f"- commit: {commit()}", f"- settings: {note}", "",
             "| claim | seed group | cell at step | margin | holds on | required | verdict | per seed (a - b) |",
             "|---|---|---|---|---|---|---|---|"]
    for v in verdicts:
        c = v["claim"]
        per_seed = ", ".join(f"{s}: {'-' if d is None else f'{d:+.2f}'}" for s, d in v["diffs"].items())
        verdict = f"not run ({c['not_run']})" if v["holds"] is None else "holds" if v["holds"] else "FAILS"
        lines.append(f"| {c['name']} ({labels[c['a']]} minus {labels[c['b']]}) | {v['group']} | "
                     f"{c['cell']} at {c['step']} | {c['margin']:+.2f} | {len(v['held'])} of {len(v['diffs'])} | "
                     f"{c['share']:.0%} | {verdict} | {per_seed} |")
    return "\n".join(lines) + "\n"
