"""The benchmark's report: a view over its cells (results: {seed: {(variant, steps): values}}).

OUT/table.md has one table per seed group (each cell the mean over the group's seeds with its range,
`mean (min..max)`), the per-seed comparisons the ablations are for and the departures table; OUT/per_seed.md every
seed's table; OUT/results.json the spec and every value.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

PROBES = [("task_from_z_task", "task <- z_task"), ("embodiment_from_z_task", "emb <- z_task"),
          ("embodiment_from_z_emb", "emb <- z_emb"), ("task_from_z_emb", "task <- z_emb"),
          ("embodiment_from_mask", "emb <- mask")]
# cell name -> (column header, digits); the probe cells first, in PROBES' order
COLUMNS = {**{name: (header, 2) for name, header in PROBES},
           "cross_correlation": ("\\|corr\\|", 3), "club_bound": ("CLUB bound", 3),
           "psnr": ("PSNR", 2), "ssim": ("SSIM", 3), "lpips": ("LPIPS", 3), "cond_ratio": ("cond_ratio", 3),
           "swap_in": ("swap in", 2), "swap_out": ("swap out", 2),
           "background_psnr": ("background PSNR", 2),
           "transfer_agent_psnr": ("transfer agent PSNR", 2), "transfer_agent_ssim": ("transfer agent SSIM", 3),
           "transfer_agent_lpips": ("transfer agent LPIPS", 3),
           "own_agent_psnr": ("own agent PSNR", 2), "transfer_psnr": ("transfer PSNR", 2),
           "transfer_probe": ("transfer probe", 2),
           # the judge (evaluation/judge.py): the share of transfers it reads as the target; its accuracy on renders
           "judge": ("judge: target", 2), "judge_renders": ("judge on renders", 2),
           # transfers to the embodiment the backbone never drew (the backbone's held_out_embodiment)
           "novel_agent_psnr": ("-> novel emb agent PSNR", 2), "novel_agent_ssim": ("-> novel emb agent SSIM", 3),
           "novel_agent_lpips": ("-> novel emb agent LPIPS", 3), "novel_probe": ("-> novel emb probe", 2),
           "novel_judge": ("-> novel emb judge", 2)}
DEPARTURE_CELLS = ("task_from_z_task", "embodiment_from_z_task", "transfer_agent_psnr", "transfer_probe", "judge",
                   "swap_in")
BASELINE = "vace_reference"  # the VACE baseline's variant (bench/variants.yaml)


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def summary(values: list[float | None], digits: int) -> str:
    """One cell over the seeds: the value itself for one seed, else `mean (min..max)`; `-` where a seed has none."""
    if not values or any(v is None for v in values):
        return "-"
    if len(values) == 1:
        return _fmt(values[0], digits)
    return f"{_fmt(statistics.fmean(values), digits)} ({_fmt(min(values), digits)}..{_fmt(max(values), digits)})"


def value(results: dict, seed: int, variant: str, steps: int, name: str) -> float | None:
    """A cell's value; the VACE baseline (which trains nothing) has the same cells at every step count."""
    return results[seed].get((variant, steps), {}).get(name)


def table(results: dict[int, dict], spec, *, per_seed: int | None = None) -> str:
    """The markdown table over the seeds of `results` (or of seed `per_seed` alone)."""
    seeds = [per_seed] if per_seed is not None else sorted(results)
    header = ["objective", "steps"] + [h for h, _ in COLUMNS.values()]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for count in spec.steps:
        for v in spec.variants:
            if not v.trains and count != spec.steps[-1]:
                continue  # the same cells at every step count: one row
            row = [v.label, str(count) if v.trains else "0"]
            for name, (_, digits) in COLUMNS.items():
                row.append(summary([value(results, s, v.slug, count, name) for s in seeds], digits))
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def margins(results: dict[int, dict], spec) -> list[str]:
    """The per-seed comparisons the ablations are for (where both variants ran): embodiment <- z_task at the first
    step count, w/o L_disentangle minus full; task <- z_task at the last, full minus w/o L_disentangle and minus
    w/o L_contrast; the transfers against FM only and the VACE baseline; the swap's locality."""
    first, last = spec.steps[0], spec.steps[-1]
    rows = []
    for title, a, b, step, name in (
            (f"emb <- z_task at step {first}, w/o L_dis minus full", "no_disentangle", "full", first,
             "embodiment_from_z_task"),
            (f"task <- z_task at step {last}, full minus w/o L_dis", "full", "no_disentangle", last,
             "task_from_z_task"),
            (f"emb <- z_task at step {last}, full minus w/o L_dis", "full", "no_disentangle", last,
             "embodiment_from_z_task"),
            (f"task <- z_task at step {last}, full minus w/o L_contrast", "full", "no_contrast", last,
             "task_from_z_task"),
            (f"transfer agent PSNR at step {last}, full minus FM only", "full", "vace_finetuned", last,
             "transfer_agent_psnr"),
            (f"transfer probe at step {last}, full minus FM only", "full", "vace_finetuned", last, "transfer_probe"),
            (f"transfer agent PSNR at step {last}, full minus VACE + reference image", "full", BASELINE, last,
             "transfer_agent_psnr"),
            (f"transfer agent PSNR at step {last}, FM only minus VACE + reference image", "vace_finetuned", BASELINE,
             last, "transfer_agent_psnr")):
        diffs = {}
        for s in sorted(results):
            x, y = value(results, s, a, step, name), value(results, s, b, step, name)
            diffs[s] = None if x is None or y is None else x - y
        if diffs and all(d is not None for d in diffs.values()):
            rows.append(f"- {title}: " + ", ".join(f"seed {s} {d:+.2f}" for s, d in diffs.items()))
    # The swap's locality: the change outside the agent mask as a share of the change inside (target: <= 1/5).
    ratios = {}
    for s in sorted(results):
        inside, outside = value(results, s, "full", last, "swap_in"), value(results, s, "full", last, "swap_out")
        if inside and outside is not None:
            ratios[s] = outside / inside
    if ratios and len(ratios) == len(results):
        rows.append(f"- swap out / swap in at step {last}, full objective ({sum(r <= 0.2 for r in ratios.values())} of "
                    f"{len(ratios)} seeds at most 1/5): " + ", ".join(f"seed {s} {r:.2f}" for s, r in ratios.items()))
    return rows


def departures_table(results: dict[int, dict], spec) -> str:
    """Per departure that ran (paper_<name> beside full at the last step count): the paper's form, the default, the
    overrides that give the paper's form, and per cell of DEPARTURE_CELLS the paper's form minus the default over
    the seeds of `results`: mean, and on how many seeds it is higher."""
    last, slugs = spec.steps[-1], spec.slugs
    described = {f"paper_{d.name}": (d.name.replace("_", " "), d.paper, d.default) for d in spec.catalogue.departures}
    described["paper_form"] = ("all of them", "the paper's form throughout", "the defaults")
    header = ["departure", "the paper's form", "default", "--set for the paper's form"] + [
        f"{COLUMNS[c][0]}: paper - default" for c in DEPARTURE_CELLS]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for slug, (name, paper, default) in described.items():
        if slug not in slugs or "full" not in slugs:
            continue
        row = [name, paper, default, " ".join(f"`{o}`" for o in spec.catalogue.variants[slug].overrides)]
        for cell in DEPARTURE_CELLS:
            diffs = [None if a is None or b is None else a - b
                     for a, b in ((value(results, s, slug, last, cell), value(results, s, "full", last, cell))
                                  for s in sorted(results))]
            known = [x for x in diffs if x is not None]
            row.append("-" if len(known) < len(diffs) or not known else
                       f"{statistics.fmean(known):+.2f} ({sum(x > 0 for x in known)} of {len(known)} higher)")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


def write(results: dict[int, dict], spec, out: Path) -> str:
    """OUT/table.md, OUT/per_seed.md and OUT/results.json; returns the text of table.md."""
    text = ""
    for group, members in spec.groups.items():
        members = [s for s in members if s in results]
        if not members:
            continue
        part = {s: results[s] for s in members}
        heading = f"{group.capitalize()} seeds {', '.join(map(str, members))}:\n\n" if spec.held_out_seeds else ""
        text += heading + table(part, spec) + "\n\n"
        lines = margins(part, spec)
        if lines:
            text += "Per seed:\n" + "\n".join(lines) + "\n\n"
        departures = departures_table(part, spec)
        if departures:
            text += (f"Departures from the paper ({group} seeds, step {spec.steps[-1]}; bench/variants.yaml):"
                     f"\n\n{departures}\n\n")
    text += spec.note() + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    (out / "per_seed.md").write_text("\n\n".join(f"Training seed {s}:\n\n{table(results, spec, per_seed=s)}"
                                                 for s in sorted(results)) + "\n")
    nested = {str(s): {v: {str(c): values for (v2, c), values in cells.items() if v2 == v}
                       for v in dict.fromkeys(v for v, _ in cells)} for s, cells in results.items()}
    (out / "results.json").write_text(json.dumps(dict(spec=spec.record(), results=nested), indent=1))
    return text
