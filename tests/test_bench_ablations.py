"""bench.ablations over several training seeds: the summary of a cell, the table, the per-seed margins, the claims
check, the reuse of a finished seed, and its refusals. The claims themselves are measured by the benchmark
(`python -m bench.ablations --check`), not by the test suite."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from bench import ablations as A


def _args(**kw):
    return SimpleNamespace(step_counts=[40, 200], variant_list=["full", "no_disentangle"], **kw)


def _cells(**values):
    return {name: values.get(name, 0.5) for name in A.COLUMNS}


def test_a_cell_over_seeds_is_its_mean_and_range():
    assert A.summary([0.25], 2) == "0.25"
    assert A.summary([0.2, 0.4, 0.9], 2) == "0.50 (0.20..0.90)"
    assert A.summary([-0.01, 0.03], 3) == "0.010 (-0.010..0.030)"
    assert A.summary([0.2, None], 2) == "-"  # a seed without the value: no mean of the others passed off as all


def test_the_table_has_a_row_per_variant_and_step_and_the_margins_per_seed():
    results = {s: {"full@40": _cells(embodiment_from_z_task=0.30 + s / 100, task_from_z_task=0.5),
                   "no_disentangle@40": _cells(embodiment_from_z_task=0.60),
                   "full@200": _cells(task_from_z_task=0.90 - s / 10, embodiment_from_z_task=0.3),
                   "no_disentangle@200": _cells(task_from_z_task=0.97, embodiment_from_z_task=0.3)} for s in (0, 2)}
    text = A.table(results, _args())
    lines = text.splitlines()
    assert len(lines) == 2 + 4 and "transfer agent PSNR" in lines[0]
    assert lines[2].startswith("| full objective | 40 | 0.50 (0.50..0.50) | 0.31 (0.30..0.32) |")
    assert A.table(results, _args(), per_seed=2).splitlines()[2].startswith("| full objective | 40 | 0.50 | 0.32 |")
    margins = A.margins(results, _args())
    assert margins[0] == "- emb <- z_task at step 40, w/o L_dis minus full: seed 0 +0.30, seed 2 +0.28"
    assert margins[1] == "- task <- z_task at step 200, full minus w/o L_dis: seed 0 -0.07, seed 2 -0.27"
    assert not any("L_contrast" in m for m in margins)  # that variant did not run
    assert margins[-1] == "- swap out / swap in at step 200, full objective (0 of 2 seeds at most 1/5): seed 0 1.00, seed 2 1.00"
    results[2]["full@200"]["swap_out"] = 0.05
    assert "(1 of 2 seeds at most 1/5): seed 0 1.00, seed 2 0.10" in A.margins(results, _args())[-1]


def test_the_cells_are_read_from_an_evaluation():
    metrics = dict(disentanglement=dict(probes={"task_from_z_task": {"accuracy": 0.9}}, mean_abs_cross_correlation=0.05,
                                        club_bound=0.01),
                   reconstruction=dict(psnr=12.0, ssim=0.3), conditioning=dict(cond_ratio=0.8),
                   cross_embodiment=dict(swap_change_inside_mask=0.6, swap_change_outside_mask=0.5,
                                         counterpart=dict(agent_psnr=11.0, agent_ssim=0.2, psnr=12.5,
                                                          references=dict(own=dict(agent_psnr=10.5))),
                                         transfer_probe=dict(target_accuracy=0.75)))
    cells = A.cells_of(metrics)
    assert set(cells) == set(A.COLUMNS)
    assert cells["task_from_z_task"] == 0.9 and cells["embodiment_from_z_task"] is None and cells["lpips"] is None
    assert (cells["transfer_agent_psnr"], cells["transfer_agent_ssim"], cells["swap_in"]) == (11.0, 0.2, 0.6)
    assert (cells["own_agent_psnr"], cells["transfer_probe"]) == (10.5, 0.75)
    # With the VACE baseline in the evaluation (--vace-baseline): its cells apart, and a row of its own.
    metrics["cross_embodiment"]["vace_baseline"] = dict(background=dict(psnr=20.0), counterpart=dict(
        agent_psnr=9.0, agent_ssim=0.1, psnr=11.0, by_target={"gripper_black": dict(agent_psnr=8.0)}))
    cells = A.cells_of(metrics, "gripper_black")
    assert (cells["vace:transfer_agent_psnr"], cells["vace:novel_agent_psnr"], cells["vace:background_psnr"]) == (
        9.0, 8.0, 20.0)
    results = {0: {"full@40": cells, "full@200": cells, "vace_finetuned@200": dict(cells, transfer_agent_psnr=10.0)}}
    args = SimpleNamespace(step_counts=[40, 200], variant_list=["full"])
    row = A.table(results, args).splitlines()[-1]
    assert row.startswith(f"| {A.VACE_ROW} | 0 |") and "| 9.00 |" in row and "| 20.00 |" in row
    assert "- transfer agent PSNR at step 200, full minus VACE + reference image: seed 0 +2.00" in A.margins(results, args)
    assert "- transfer agent PSNR at step 200, FM only minus VACE + reference image: seed 0 +1.00" in A.margins(results, args)


def _claim(**kw):
    return dict(dict(name="L_dis lowers the leak", cell="embodiment_from_z_task", step=40, a="no_disentangle", b="full",
                     margin=0.15, share=0.5), **kw)


def test_a_claim_holds_on_a_share_of_each_seed_group_and_the_report_names_them():
    results = {s: {"full@40": _cells(embodiment_from_z_task=0.30), "no_disentangle@40": _cells(embodiment_from_z_task=v)}
               for s, v in ((0, 0.60), (1, 0.40), (7, 0.50), (8, 0.31))}
    verdicts = A.check(results, [_claim()], {"tuning": [0, 1], "held-out": [7, 8]})
    tuning, held = verdicts
    assert (tuning["group"], tuning["held"], tuning["holds"]) == ("tuning", [0], True)  # 1 of 2 >= 50%
    assert (held["group"], held["held"], held["holds"]) == ("held-out", [7], True)
    assert held["diffs"][8] == pytest.approx(0.01)
    strict = A.check(results, [_claim(share=1.0)], {"tuning": [0, 1], "held-out": []})
    assert len(strict) == 1 and not strict[0]["holds"]
    report = A.claims_report(verdicts, command="python -m bench.ablations --check", note="tiny")
    assert "| L_dis lowers the leak (w/o L_disentangle minus full objective) | tuning |" in report
    assert "1 of 2 | 50% | holds | 0: +0.30, 1: +0.10 |" in report and "- commit: " in report
    missing = A.check({0: {"full@40": _cells()}}, [_claim()], {"tuning": [0]})
    assert missing[0]["measured"] == [] and not missing[0]["holds"]  # a variant that did not run proves nothing


def test_the_shipped_claims_file_loads_against_the_default_benchmark():
    args = SimpleNamespace(step_counts=[40, 200], variant_list=list(A.VARIANTS), variants=",".join(A.VARIANTS),
                           steps="40,200")
    claims = A.load_claims(A.ROOT / "bench" / "claims.yaml", args)
    assert claims and all(c["a"] != c["b"] for c in claims)


def test_a_claim_this_run_leaves_out_is_reported_not_run_and_a_file_with_none_it_measures_is_refused(tmp_path):
    args = SimpleNamespace(step_counts=[200], variant_list=["full", "vace_finetuned"], variants="full,vace_finetuned",
                           steps="200")
    runnable = _claim(name="table 2", cell="transfer_probe", step=200, a="full", b="vace_finetuned", margin=0.0)
    path = tmp_path / "claims.yaml"
    path.write_text(__import__("yaml").safe_dump({"claims": [_claim(), _claim(step=200), runnable]}))
    loaded = A.load_claims(path, args)
    assert [c["not_run"] for c in loaded] == [
        "variant no_disentangle not among --variants; step 40 not among --steps",
        "variant no_disentangle not among --variants", None]
    results = {0: {"full@200": _cells(transfer_probe=0.5), "vace_finetuned@200": _cells(transfer_probe=0.4)}}
    verdicts = A.check(results, loaded, {"tuning": [0], "held-out": []})
    assert [v["holds"] for v in verdicts] == [None, None, True]  # not run is neither held nor failed
    report = A.claims_report(verdicts, command="python -m bench.ablations --check", note="tiny")
    assert "| not run (variant no_disentangle not among --variants) |" in report
    path.write_text(__import__("yaml").safe_dump({"claims": [_claim(), _claim(step=200)]}))
    with pytest.raises(ValueError, match="this run measures none of its claims"):
        A.load_claims(path, args)


@pytest.mark.parametrize("edit, what", [(dict(cell="nope"), "cell 'nope'"), (dict(step=0), "step 0"),
                                        (dict(a="nope"), "variant 'nope'"), (dict(share=0), "share 0"),
                                        (dict(extra=1), "needs exactly the keys")])
def test_a_bad_claim_is_refused_naming_the_file_and_the_claim(tmp_path, capsys, edit, what):
    claims = tmp_path / "claims.yaml"
    claims.write_text(__import__("yaml").safe_dump({"claims": [_claim(), _claim(**edit)]}))
    with pytest.raises(SystemExit) as exc:
        A.main(["--out", str(tmp_path / "out"), "--check", str(claims)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert f"{claims}, claim 2: " in err and what in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, what", [(["--seeds", "0,0"], "--seeds"), (["--seeds", "0,x"], "--seeds"),
                                        (["--steps", "200,40"], "--steps"),
                                        (["--seeds", "0,1", "--held-out-seeds", "1"], "--held-out-seeds"), (["--variants", "full,nope"], "--variants"),
                                        (["--jobs", "0"], "--jobs")])
def test_bad_arguments_are_refused_in_one_line(tmp_path, capsys, argv, what):
    with pytest.raises(SystemExit) as exc:
        A.main(["--out", str(tmp_path / "out"), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and what in err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_each_departure_switches_back_a_real_config_key_and_the_paper_form_all_of_them():
    from core.config import Config
    from core.config_io import load_config

    def config(overrides):
        return load_config(Config, ["--config", str(A.ROOT / "configs" / "demo.yaml"), *overrides])

    base = config([])
    for d in A.DEPARTURES:
        assert config(A.VARIANTS[f"paper_{d['name']}"][1]) != base, d["name"]  # each `set` parses, changes something
    everything = config(A.VARIANTS["paper_form"][1])
    c = everything.club
    assert (c.estimator_steps, c.standardize, c.hinge) == (1, False, False)
    assert (everything.loss.contrast, everything.loss.temperature) == ("infonce", 1.0)
    assert everything.optim.group_settings("gate") == (1.0, everything.optim.weight_decay)  # as every other group
    assert A.ABLATIONS == ("full", "no_disentangle", "no_contrast", "vace_finetuned")


def test_the_departures_table_gives_paper_minus_default_per_departure():
    results = {s: {"full@200": _cells(task_from_z_task=0.8, transfer_probe=0.3),
                   "paper_hinge@200": _cells(task_from_z_task=0.6 + s / 10, transfer_probe=0.3)} for s in (0, 1, 2)}
    args = SimpleNamespace(step_counts=[200], variant_list=["full", "paper_hinge"])
    lines = A.departures_table(results, args).splitlines()
    assert len(lines) == 3 and lines[2].startswith("| hinge | the bound itself | club.hinge=true")
    assert "`club.hinge=false`" in lines[2] and "| -0.10 (0 of 3 higher) |" in lines[2]
    assert "| +0.00 (0 of 3 higher) |" in lines[2]
    assert A.departures_table(results, SimpleNamespace(step_counts=[200], variant_list=["full"])) == ""


def _folder(root: Path, name: str, *, groups: dict, cells: dict, identity="same", **settings) -> str:
    folder = root / name
    for seed in cells:
        (folder / f"seed-{seed}").mkdir(parents=True)
        (folder / f"seed-{seed}" / "cells.json").write_text(json.dumps(dict(identity=identity, seed=seed, cells={})))
    record = dict(settings=dict(dict(clips=96, mask="tracked", out=str(folder), variants="x"), **settings),
                  groups=groups, results={str(s): c for s, c in cells.items()})
    (folder / "results.json").write_text(json.dumps(record))
    return str(folder)


def test_runs_made_apart_merge_into_one_report_and_unlike_runs_are_refused(tmp_path, capsys):
    a = _folder(tmp_path, "a", groups={"tuning": [0], "held-out": [100]},
                cells={0: {"full@200": _cells()}, 100: {"full@200": _cells()}})
    b = _folder(tmp_path, "b", groups={"tuning": [], "held-out": [100, 101]},
                cells={100: {"paper_hinge@200": _cells(task_from_z_task=0.2)},
                       101: {"full@200": _cells(), "paper_hinge@200": _cells(task_from_z_task=0.4)}})
    results, groups, _ = A.merge([a, b])
    assert groups == {"tuning": [0], "held-out": [100, 101]}
    assert set(results[100]) == {"full@200", "paper_hinge@200"} and results[101]["paper_hinge@200"]["task_from_z_task"] == 0.4
    out = tmp_path / "merged"
    assert A.main(["--merge", a, b, "--out", str(out)]) == 0
    table = (out / "table.md").read_text()
    assert "Departures from the paper (held-out seeds, step 200" in table and "| -0.20 (0 of 2 higher) |" in table
    for other, what in ((_folder(tmp_path, "c", groups={"tuning": [1]}, cells={1: {}}, clips=48), "other settings (clips)"),
                        (_folder(tmp_path, "d", groups={"tuning": [1]}, cells={1: {}}, identity="x"), "other code"),
                        (_folder(tmp_path, "e", groups={"tuning": [100]}, cells={100: {}}), "seed 100 is a tuning seed")):
        with pytest.raises(SystemExit):
            A.main(["--merge", a, other, "--out", str(tmp_path / "no")])
        assert what in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_seeds_in_two_processes_then_a_rerun_reuses_them(tmp_path, capsys):
    """A tiny benchmark (2 variants, 2 step counts, a tuning and a held-out seed, 2 jobs; 207 s on the 2-core machine
    while a benchmark ran beside it): the tables give each group, per_seed.md and results.json hold each seed, the
    check writes its dated report; a rerun with the same settings trains nothing, one with a variant more trains
    only that variant, and one with other settings retrains."""
    out = tmp_path / "ablations"
    claims = tmp_path / "claims.yaml"
    claims.write_text(__import__("yaml").safe_dump({"claims": [
        _claim(step=2, margin=-1.0, share=1.0, name="always"), _claim(step=2, margin=2.0, share=1.0, name="never")]}))
    argv = ["--out", str(out), "--backbone", "tiny", "--clips", "12", "--held-out", "12", "--frames", "5", "--size", "16",
            "--batch-size", "4", "--steps", "1,2", "--variants", "full,no_disentangle", "--seeds", "0", "--held-out-seeds", "1", "--jobs", "2",
            "--swap-clips", "4", "--check", str(claims), "--sample-steps", "2"]
    assert A.main(argv) == 1  # the claim "never" fails
    first = capsys.readouterr().out
    assert "holds: always (tuning seeds: 1 of 1)" in first and "FAILS: never (held-out seeds: 0 of 1)" in first
    report = next(out.glob("claims-*.md")).read_text()
    assert "| always (w/o L_disentangle minus full objective) | held-out |" in report and "- machine: " in report
    results = json.loads((out / "results.json").read_text())["results"]
    assert set(results) == {"0", "1"} and set(results["0"]) == {"full@1", "no_disentangle@1", "full@2",
                                                               "no_disentangle@2"}
    assert results["0"]["full@2"]["transfer_psnr"] is not None  # the held-out clips have counterparts
    assert "Tuning seeds 0:" in first and "Held-out seeds 1:" in first
    assert "tuning seeds 0; held-out seeds 1 (mean (min..max) over the seeds)" in first
    assert "Training seed 1:" in (out / "per_seed.md").read_text()
    kept = out / "seed-1" / "cells.json"
    stamp = kept.stat().st_mtime_ns
    A.main(argv[:-2] + ["--sample-steps", "2"])  # the same settings: reused
    assert capsys.readouterr().out == first and kept.stat().st_mtime_ns == stamp
    evaluated = (out / "seed-1" / "full" / "eval-step-2" / "metrics.json").stat().st_mtime_ns
    more = argv[:-2] + ["--sample-steps", "2"]
    more[more.index("full,no_disentangle")] = "full,no_disentangle,no_contrast"
    A.main(more)  # one more variant: only it trains
    added = json.loads(kept.read_text())["cells"]
    assert added["full@2"] == results["1"]["full@2"] and "no_contrast@2" in added
    assert (out / "seed-1" / "full" / "eval-step-2" / "metrics.json").stat().st_mtime_ns == evaluated
    stamp = kept.stat().st_mtime_ns
    A.main([*argv[:-2], "--sample-steps", "1", "--seeds", "1", "--held-out-seeds", "", "--jobs", "1"])  # retrained
    assert kept.stat().st_mtime_ns != stamp
    assert json.loads(kept.read_text())["cells"]["full@2"] != results["1"]["full@2"]


def test_a_seed_stopped_after_a_cell_keeps_it_and_goes_on_from_it(tmp_path, monkeypatch):
    """run_seed keeps its cells after each one: a stop in the second variant loses that one alone."""
    calls, stop = [], [True]

    def evaluate(run, overrides, count, **kw):
        calls.append(f"{run.name}@{count}")
        if len(calls) == 2 and stop[0]:
            raise KeyboardInterrupt
        return {"psnr": float(len(calls))}

    monkeypatch.setattr(A, "evaluate_variant", evaluate)
    monkeypatch.setattr(A, "_identity", lambda args: "same")
    args = SimpleNamespace(out=str(tmp_path), step_counts=[200], variant_list=["full", "no_disentangle"],
                           backbone_overrides=[], overrides=[], vace_baseline=False)
    with pytest.raises(KeyboardInterrupt):
        A.run_seed(3, args, tmp_path, tmp_path)
    assert json.loads((tmp_path / "seed-3" / "cells.json").read_text())["cells"] == {"full@200": {"psnr": 1.0}}
    stop[0] = False
    assert A.run_seed(3, args, tmp_path, tmp_path) == {"full@200": {"psnr": 1.0}, "no_disentangle@200": {"psnr": 3.0}}
    assert calls == ["full@200", "no_disentangle@200", "no_disentangle@200"]


def test_the_vace_baseline_adds_cells_and_retrains_nothing_else(tmp_path, monkeypatch):
    """--vace-baseline is not part of a seed's identity (a run without it reuses every kept cell, as a run on the
    same folder with it does); a kept full cell without the baseline's cells is recomputed when a run asks for them."""
    calls = []

    def evaluate(run, overrides, count, **kw):
        calls.append(run.name)
        return {"psnr": 1.0} | ({"vace:background_psnr": 2.0} if kw["args"].vace_baseline and run.name == "full" else {})

    monkeypatch.setattr(A, "evaluate_variant", evaluate)
    monkeypatch.setattr(A, "SOURCES", ())
    args = SimpleNamespace(out=str(tmp_path), step_counts=[200], variant_list=["full", "no_disentangle"],
                           backbone_overrides=[], overrides=[], vace_baseline=False, backbone_identity="b")
    A.run_seed(3, args, tmp_path, tmp_path)
    assert A._identity(args) == A._identity(SimpleNamespace(**vars(args) | dict(vace_baseline=True)))
    args.vace_baseline = True
    assert A.run_seed(3, args, tmp_path, tmp_path)["full@200"] == {"psnr": 1.0, "vace:background_psnr": 2.0}
    args.vace_baseline = False
    A.run_seed(3, args, tmp_path, tmp_path)
    assert calls == ["full", "no_disentangle", "full"]  # the baseline's cells once, then every cell reused


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in state  # a zombie waiting for init to reap it has ended


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads process states from /proc")
def test_a_worker_ends_itself_when_the_benchmark_is_killed(tmp_path):
    """`--jobs N` workers train on after their parent is killed unless they watch it: bench.ablations gives each
    worker `_exit_with(parent)`, which ends it within a second or two of the parent's death."""
    parent = subprocess.Popen([sys.executable, "-c", (
        "import os, subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import os, sys, time\\n"
        "from bench.ablations import _exit_with\\n_exit_with(int(sys.argv[1]))\\n"
        "print(os.getpid(), flush=True)\\ntime.sleep(120)', str(os.getpid())], stdout=subprocess.PIPE, text=True)\n"
        "print(child.stdout.readline().strip(), flush=True)\ntime.sleep(120)\n")],
        cwd=A.ROOT, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())  # printed once the worker watches its parent
    assert _alive(worker)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 20
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(worker)
