"""Running a benchmark: its data written (or reused), then each seed's cells looked up in the store or computed.

The data: training shards (data seed 0) and held-out shards (data seed 1, with counterparts: each clip also drawn
with every other embodiment's look) written by data.synthetic with the benchmark's prompts, and, on a pretrained
backbone, the training shards' frozen features precomputed once (data.precompute). Each is reused when a key file
beside it (OUT/<folder>.key.json) holds the same key: what it was made from (settings, the digest of its inputs and
the normalised source of the code that made it, bench/keys.py), and said so.

A seed's cells: per variant, per step count in increasing order, the cell's key (bench/cells.py) is looked up; a
cell not stored is computed in the variant's run directory (OUT/runs/seed-<seed>/<variant>): trained on from the
run's checkpoint when the run stands at the cell's schedule so far (OUT/runs/.../chain.json records the training
key the run's newest export was trained to), else trained afresh through the schedule, then evaluated and stored.
A cell whose training half is the run's already (an evaluation setting changed) is evaluated again, not trained.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from bench import keys
from bench.cells import Cell, Store, cell_key, config_part, evaluation_key, training_key
from bench.fit import fit, resolve
from bench.measure import measure
from bench.provenance import commit, machine
from core import atomic
from core.outputs import read_marker
from evaluation.evaluate import EvalSettings


@dataclass(frozen=True)
class Data:
    """The benchmark's data: where it is and the digests of its files (what a cell's key holds)."""

    train: Path
    held_out: Path
    train_digest: str
    held_out_digest: str
    judge: Path | None = None  # the embodiment judge of the transfers (bench/judge.py), trained once per benchmark
    judge_digest: str | None = None


def _reusable(path: Path, key: str) -> bool:
    """`path` (a finished output folder, or a file) was made under `key`."""
    marker = read_marker(path) if path.is_dir() else None
    made = path.is_file() or bool(marker and marker.get("state") == "done")
    stamp = path.with_name(path.name + ".key.json")
    return made and stamp.is_file() and json.loads(stamp.read_text()).get("key") == key


def _made(folder: Path, key: str, parts: dict) -> None:
    atomic.write_text(folder.with_name(folder.name + ".key.json"), json.dumps(dict(key=key, parts=parts), indent=1))


def _shards_digest(folder: Path) -> str:
    return keys.files_digest(sorted(folder.glob("*.tar")))


def _once(folder: Path, parts: dict, make, say) -> None:
    """`make()` writes `folder` unless a key file beside it holds the key of `parts`; says which it was."""
    key = keys.digest(parts)
    if _reusable(folder, key):
        say(f"reused: {folder} (the same {', '.join(parts)})")
        return
    started = time.time()
    make()
    _made(folder, key, parts)
    say(f"computed: {folder} ({time.time() - started:.0f} s)")


def prepare(spec, say=print) -> Data:
    """The training and held-out shards (and, on a pretrained backbone, the training features) of `spec`."""
    from bench.judge import train_judge
    from data.synthetic.shards import write_dataset

    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    kw = dict(frames=spec.frames, height=spec.size, width=spec.size, image_size=32, prompts=spec.prompts)
    written = keys.code_digest(["data.synthetic.shards"])
    train_raw, held = out / "train-data", out / "held-out"
    _once(train_raw, dict(settings=dict(kw, num_clips=spec.clips, seed=0), code=written, versions=keys.versions()),
          lambda: write_dataset(out=str(train_raw), num_clips=spec.clips, seed=0, **kw), say)
    _once(held, dict(settings=dict(kw, num_clips=spec.held_out, seed=1, counterparts=True), code=written,
                     versions=keys.versions()),
          lambda: write_dataset(out=str(held), num_clips=spec.held_out, seed=1, counterparts=True, **kw), say)
    train_data = train_raw
    if spec.backbone.name != "tiny":  # the frozen encoders' work done once: every run trains from the features
        from data.precompute import main as precompute_main

        train_data = out / "train-features"
        argv = ["--shards", str(train_raw), "--out", str(train_data), "--config", str(Path(__file__).parents[1] /
                "configs" / "demo.yaml"), f"data.num_frames={spec.frames}", f"data.height={spec.size}",
                f"data.width={spec.size}", *spec.backbone.overrides]

        def make():
            if precompute_main(argv) != 0:
                raise RuntimeError(f"precompute of {train_raw} failed")

        _once(train_data, dict(shards=_shards_digest(train_raw), backbone=spec.backbone.digest,
                               settings=[a for a in argv if "=" in a and not a.startswith("model.")],
                               code=keys.code_digest(["data.precompute"]), versions=keys.versions()), make, say)
    judge = out / "judge.pt"
    _once(judge, dict(settings=dict(clips=spec.clips, frames=spec.frames, size=spec.size, mask=spec.mask),
                      code=keys.code_digest(["bench.judge"]), versions=keys.versions()),
          lambda: say("judge: "
                      f"{train_judge(judge, clips=spec.clips, frames=spec.frames, size=spec.size, mask=spec.mask)}"),
          say)
    return Data(train_data, held, _shards_digest(train_data), _shards_digest(held), judge,
                keys.files_digest([judge]))


def eval_settings(spec, *, export: Path, held_out: Path, out: Path, seed: int, baseline: bool,
                  judge: Path | None) -> EvalSettings:
    return EvalSettings(export=str(export), shards=str(held_out), out=str(out), steps=spec.sample_steps,
                        max_clips=spec.held_out, videos=2, seed=seed, num_frames=spec.frames, height=spec.size,
                        width=spec.size, swap_clips=spec.swap_clips, agent_words=spec.agent_words, mask=spec.mask,
                        lpips_weights=spec.lpips_weights, vace_baseline=baseline,
                        judge=str(judge) if judge else None)


def _measured(settings: EvalSettings, data: Data) -> dict:
    """The evaluation's settings as a key holds them: the LPIPS weights and the judge by their digests, not paths."""
    measured = dict(settings.measured(), judge=data.judge_digest)
    if settings.lpips_weights:
        path = Path(settings.lpips_weights)
        measured["lpips_weights"] = keys.files_digest(sorted(path.glob("*")) if path.is_dir() else [path])
    return measured


def _chain(run: Path) -> str | None:
    path = run / "chain.json"
    return json.loads(path.read_text())["training"] if path.is_file() and (run / "export").is_dir() else None


@dataclass(frozen=True)
class Planned:
    """A cell of a run and everything its computation needs: its key and key parts, its run directory, its
    evaluation's settings, and how to resolve its config at a step count."""

    cell: Cell
    key: str
    parts: dict
    run: Path
    settings: EvalSettings
    schedule: tuple[int, ...]
    trains: bool
    overrides: tuple[str, ...]


def _training(spec, data: Data, *, run: Path, overrides, seed: int, trains: bool, schedule: tuple[int, ...]) -> dict:
    cfg = resolve(overrides, train_data=data.train, run=run, steps=max(schedule[-1], 1), seed=seed, frames=spec.frames,
                  size=spec.size, batch_size=spec.batch_size, resume=False)
    return training_key(config=config_part(cfg, trains=trains), schedule=schedule, data=data.train_digest,
                        backbone=spec.backbone.digest, versions=keys.versions())


def plan(seed: int, spec, data: Data) -> list[Planned]:
    """The cells of `seed` in the order they are computed: per variant, its step counts in increasing order (an
    untrained variant's cells share one key: the same at every step count)."""
    cells = []
    for variant in spec.variants:
        run = Path(spec.out) / "runs" / f"seed-{seed}" / variant.slug
        overrides = (*spec.backbone.overrides, *variant.overrides, *spec.overrides)
        for i, count in enumerate(spec.steps):
            schedule = tuple(spec.steps[:i + 1]) if variant.trains else (0,)
            tk = _training(spec, data, run=run, overrides=overrides, seed=seed, trains=variant.trains,
                           schedule=schedule)
            settings = eval_settings(spec, export=run / "export", held_out=data.held_out,
                                     out=run / f"eval-step-{count}",
                                     seed=seed, baseline=not variant.trains, judge=data.judge)
            ek = evaluation_key(settings=_measured(settings, data), held_out=data.held_out_digest)
            cells.append(Planned(Cell(seed, variant.slug, count), cell_key(tk, ek), dict(training=tk, evaluation=ek),
                                 run, settings, schedule, variant.trains, overrides))
    return cells


def train_to(p: Planned, spec, data: Data, *, quiet: bool = False) -> Path:
    """`p`'s run trained to its training (on from the run's checkpoint when the run stands at the schedule before it,
    else afresh through the schedule), unless it stands there already; returns its export."""
    tk = keys.digest(p.parts["training"])
    if _chain(p.run) != tk:
        before = p.schedule[:-1]
        on = bool(before) and _chain(p.run) == keys.digest(_training(
            spec, data, run=p.run, overrides=p.overrides, seed=p.cell.seed, trains=p.trains, schedule=before))
        (p.run / "chain.json").unlink(missing_ok=True)  # until the run stands at a known training again
        for j, steps in enumerate([p.schedule[-1]] if on else p.schedule):
            cfg = resolve(p.overrides, train_data=data.train, run=p.run, steps=max(steps, 1), seed=p.cell.seed,
                          frames=spec.frames, size=spec.size, batch_size=spec.batch_size, resume=on or j > 0)
            fit(cfg, trains=p.trains, quiet=quiet)
        atomic.write_text(p.run / "chain.json", json.dumps(dict(training=tk, schedule=p.schedule)))
    return p.run / "export"


def export_of(seed: int, variant: str, spec, data: Data) -> Path:
    """The export of `variant`'s cell at the last step count from `seed` (its run trained to it if it is not)."""
    last = [p for p in plan(seed, spec, data) if p.cell.variant == variant][-1]
    return train_to(last, spec, data, quiet=True)


def run_seed(seed: int, spec, data: Data, *, threads: int | None = None, quiet: bool = False,
             compute: bool = True) -> tuple[dict, list]:
    """Every variant of `spec` at every step count from training seed `seed`: ({(variant, steps): values}, the
    events: (what, cell, why), what being "reused", "computed" or, with `compute` False, "missing")."""
    if threads is not None:
        import torch
        torch.set_num_threads(threads)
    store, results, events, features = Store(spec.cache), {}, [], {}
    provenance = dict(commit=commit(), machine=machine())
    for p in plan(seed, spec, data):
        kept = store.get(p.key)
        if kept is not None:
            results[(p.cell.variant, p.cell.steps)] = kept["values"]
            events.append(("reused", p.cell, ""))
            continue
        why = store.why_new(p.cell, p.parts)
        if not compute:
            events.append(("missing", p.cell, why))
            continue
        started = time.time()
        train_to(p, spec, data, quiet=quiet)
        values = measure(p.settings, novel=spec.backbone.novel, quiet=quiet, features=features)
        store.put(p.key, p.cell, p.parts, values, seconds=time.time() - started, provenance=provenance)
        results[(p.cell.variant, p.cell.steps)] = values
        events.append(("computed", p.cell, why))
    return results, events


def exit_with(parent: int) -> None:
    """A worker's initializer: the worker ends itself when its parent is gone (killed by SIGTERM or SIGKILL, which
    leaves a ProcessPoolExecutor's workers training on otherwise)."""
    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(130)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def run_all(spec, data: Data, say=print) -> dict[int, dict]:
    """Every seed's cells, `spec.jobs` seeds at once (each worker in its own process with its share of the CPU
    threads: 2 threads each on 2 cores ran 10-20x slower); says what was reused and what computed, and why."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    seeds = list(spec.seeds)
    jobs = min(spec.jobs, len(seeds))
    if jobs == 1:
        done = {seed: run_seed(seed, spec, data) for seed in seeds}
    else:
        threads = max(1, (os.cpu_count() or 1) // jobs)
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn"), initializer=exit_with,
                                 initargs=(os.getpid(),)) as pool:
            futures = {seed: pool.submit(run_seed, seed, spec, data, threads=threads, quiet=True) for seed in seeds}
            done = {seed: future.result() for seed, future in futures.items()}
    say_events([e for _, evs in done.values() for e in evs], say)
    return {seed: results for seed, (results, _) in done.items()}


def say_events(events: list, say=print) -> None:
    """One line of counts, then one line per cell not reused, with why."""
    counts = {what: sum(e[0] == what for e in events) for what in ("reused", "computed", "missing")}
    say("cells: " + ", ".join(f"{n} {what}" for what, n in counts.items() if n or what != "missing"))
    for what, cell, why in events:
        if what != "reused":
            say(f"  {what} {cell}: {why}")
