"""What a rerun of the ablation benchmark costs after an edit, at one or more commits, side by side.

    python -m bench.rerun_cost --ref HEAD --ref 7daead8 [--work runs/rerun-cost] [--report FILE] -- ARGS...

For each commit REF: a detached git worktree of it under WORK, then `python -m bench.ablations ARGS --out OUT` run
three times in it, each timed: cold (nothing stored), after an edit of a docstring (the module docstring of
data/ingest/egodex.py, code no cell runs), and after an edit of one departure's overrides (the `set:` of
`estimator_steps` in the YAML file of the commit that holds the departures: `club.estimator_steps=1` becomes 2). A
benchmark that keys its cells by what they consumed computes nothing after the first edit and only that departure's
variant after the second; one that keys a seed by every source file recomputes every cell after the first and, if it
does not hash bench/, nothing after the second (stale cells served). Prints a markdown table (minutes per run, and
the benchmark's own line of cell counts where it prints one) and writes it to FILE (default
results/rerun-cost-<machine>-<date>-<commit>.md). Run it with OMP_NUM_THREADS set (one thread per job): the three
runs of every commit share the machine with nothing else of this command.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import date
from pathlib import Path

from bench.provenance import commit, machine

ROOT = Path(__file__).resolve().parents[1]
DOCSTRING_FILE = "data/ingest/egodex.py"
DEPARTURE = ("set: [club.estimator_steps=1]", "set: [club.estimator_steps=2]")


class EditError(ValueError):
    """The commit's tree does not hold what an edit changes (named in the message)."""


def edit_docstring(tree: Path) -> str:
    """Adds a sentence to the module docstring of DOCSTRING_FILE in `tree`; what was edited."""
    path = tree / DOCSTRING_FILE
    text = path.read_text()
    match = re.match(r'(\s*(?:#[^\n]*\n\s*)*)("""|\'\'\')', text)
    if match is None:
        raise EditError(f"{path}: no module docstring to edit")
    at = match.end()
    path.write_text(text[:at] + "(A sentence added by bench.rerun_cost.) " + text[at:])
    return f"{DOCSTRING_FILE}: its module docstring"


def edit_departure(tree: Path) -> str:
    """Changes the estimator_steps departure's override in whichever bench/*.yaml of `tree` holds it; what was
    edited."""
    old, new = DEPARTURE
    holders = [p for p in sorted((tree / "bench").glob("*.yaml")) if old in p.read_text()]
    if len(holders) != 1:
        raise EditError(f"{tree / 'bench'}: {len(holders)} YAML files hold {old!r}, need exactly one")
    path = holders[0]
    path.write_text(path.read_text().replace(old, new, 1))
    return f"{path.relative_to(tree)}: {old} -> {new}"


EDITS = (("cold", None), ("after a docstring edit", edit_docstring), ("after a departure's edit", edit_departure))


@dataclass
class Run:
    ref: str
    sha: str
    case: str
    edited: str
    minutes: float
    cells: str
    status: int


def worktree(ref: str, work: Path) -> tuple[Path, str]:
    """A fresh detached worktree of `ref` under `work`; (its path, the short commit)."""
    sha = subprocess.run(["git", "rev-parse", "--short", f"{ref}^{{commit}}"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.strip()
    tree = work / f"tree-{sha}"
    if tree.exists():
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
        shutil.rmtree(tree, ignore_errors=True)
    subprocess.run(["git", "worktree", "add", "--detach", "--quiet", str(tree), sha], cwd=ROOT, check=True)
    return tree, sha


def bench_once(tree: Path, out: Path, args: list[str], log: Path) -> tuple[float, str, int]:
    """`python -m bench.ablations ARGS --out OUT` in `tree` (its own code imported); (minutes, the cells line,
    exit status)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    started = time.perf_counter()
    with log.open("w") as f:
        status = subprocess.run([sys.executable, "-m", "bench.ablations", *args, "--out", str(out)], cwd=tree,
                                env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    minutes = (time.perf_counter() - started) / 60
    cells = next((line.strip() for line in log.read_text().splitlines() if line.startswith("cells:")), "")
    return minutes, cells, status


def measure(ref: str, args: list[str], work: Path, say=print) -> list[Run]:
    tree, sha = worktree(ref, work)
    out = work / f"out-{sha}"
    shutil.rmtree(out, ignore_errors=True)
    runs = []
    try:
        for case, edit in EDITS:
            edited = edit(tree) if edit is not None else ""
            log = work / f"{sha}-{len(runs)}.log"
            minutes, cells, status = bench_once(tree, out, args, log)
            runs.append(Run(ref, sha, case, edited, minutes, cells, status))
            say(f"{ref} ({sha}) {case}: {minutes:.2f} min{f', {cells}' if cells else ''}"
                f"{f', exit {status} (log {log})' if status else ''}")
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
    return runs


def table(runs: list[Run]) -> str:
    lines = ["| commit | run | minutes | what the benchmark said | exit |", "|---|---|---:|---|---:|"]
    for r in runs:
        lines.append(f"| {r.ref} ({r.sha}) | {r.case} | {r.minutes:.2f} | {r.cells or '(no cell counts printed)'} "
                     f"| {r.status} |")
    return "\n".join(lines) + "\n"


def report(runs: list[Run], command: str) -> str:
    edits = sorted({r.edited for r in runs if r.edited})
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    return (f"# What a rerun of the ablation benchmark costs after an edit\n\n"
            f"Command: `{command}`\n\nMachine: {machine()}; OMP_NUM_THREADS={threads};"
            f" {date.today().isoformat()}, run from commit {commit()}.\n\n"
            f"Each commit's three runs share one output folder: cold, then after each edit in turn. The edits:\n"
            + "".join(f"- {e}\n" for e in edits) + "\n" + table(runs))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ours, bench_args = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    parser = argparse.ArgumentParser(prog="python -m bench.rerun_cost", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ref", action="append", required=True, help="a commit to measure (repeatable)")
    parser.add_argument("--work", default="runs/rerun-cost", help="where the worktrees and outputs go")
    parser.add_argument("--report", default=None, help="the markdown report (default results/rerun-cost-...md)")
    args = parser.parse_args(ours)
    if any(a == "--out" or a.startswith("--out=") for a in bench_args):
        parser.error("the benchmark's --out is this command's: leave it out of ARGS")
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    runs = []
    for ref in args.ref:
        try:
            runs += measure(ref, bench_args, work)
        except (EditError, subprocess.CalledProcessError) as e:
            parser.error(f"--ref {ref}: {e}")
    command = "python -m bench.rerun_cost " + " ".join(argv)
    text = report(runs, command)
    cpus = os.cpu_count()
    path = Path(args.report) if args.report else (
        ROOT / "results" / f"rerun-cost-cpu{cpus}-{date.today().isoformat()}-{commit()}.md")
    path.write_text(text)
    print(table(runs), end="")
    print(f"report: {path}")
    return 1 if any(r.status for r in runs) else 0


if __name__ == "__main__":
    raise SystemExit(main())
