"""bench.ablations: the report over seeds, the claims check, the variants file, the refusals, and the cells keyed by
what they consumed -- on the real cache, by runs of the command on a copy of the package whose files are edited
between runs. The claims themselves are measured by the benchmark (`python -m bench.ablations --check`), not here."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from bench import ablations as A
from bench import claims as C
from bench import keys
from bench import report as R
from bench import variants as V

ROOT = Path(__file__).resolve().parents[1]
CATALOGUE = V.load()


def _spec(steps=(40, 200), slugs=("full", "no_disentangle"), **kw):
    return SimpleNamespace(steps=tuple(steps), variants=tuple(CATALOGUE.variants[s] for s in slugs), slugs=tuple(slugs),
                           catalogue=CATALOGUE, **kw)


def _cells(**values):
    return {name: values.get(name, 0.5) for name in R.COLUMNS}


def test_a_cell_over_seeds_is_its_mean_and_range():
    assert R.summary([0.25], 2) == "0.25"
    assert R.summary([0.2, 0.4, 0.9], 2) == "0.50 (0.20..0.90)"
    assert R.summary([-0.01, 0.03], 3) == "0.010 (-0.010..0.030)"
    assert R.summary([0.2, None], 2) == "-"  # a seed without the value: no mean of the others passed off as all


def test_the_table_has_a_row_per_variant_and_step_and_the_margins_per_seed():
    results = {s: {("full", 40): _cells(embodiment_from_z_task=0.30 + s / 100, task_from_z_task=0.5),
                   ("no_disentangle", 40): _cells(embodiment_from_z_task=0.60),
                   ("full", 200): _cells(task_from_z_task=0.90 - s / 10, embodiment_from_z_task=0.3),
                   ("no_disentangle", 200): _cells(task_from_z_task=0.97, embodiment_from_z_task=0.3)} for s in (0, 2)}
    lines = R.table(results, _spec()).splitlines()
    assert len(lines) == 2 + 4 and "transfer agent PSNR" in lines[0]
    assert lines[2].startswith("| full objective | 40 | 0.50 (0.50..0.50) | 0.31 (0.30..0.32) |")
    assert R.table(results, _spec(), per_seed=2).splitlines()[2].startswith("| full objective | 40 | 0.50 | 0.32 |")
    margins = R.margins(results, _spec())
    assert margins[0] == "- emb <- z_task at step 40, w/o L_dis minus full: seed 0 +0.30, seed 2 +0.28"
    assert margins[1] == "- task <- z_task at step 200, full minus w/o L_dis: seed 0 -0.07, seed 2 -0.27"
    assert not any("L_contrast" in m for m in margins)  # that variant did not run
    assert margins[-1] == ("- swap out / swap in at step 200, full objective (0 of 2 seeds at most 1/5): "
                           "seed 0 1.00, seed 2 1.00")
    results[2][("full", 200)]["swap_out"] = 0.05
    assert "(1 of 2 seeds at most 1/5): seed 0 1.00, seed 2 0.10" in R.margins(results, _spec())[-1]


def test_the_vace_baseline_is_a_row_of_its_own_that_trains_nothing():
    baseline = CATALOGUE.variants["vace_reference"]
    assert not baseline.trains and "vace_reference" in CATALOGUE.ablations
    cells = dict.fromkeys(R.COLUMNS) | dict(transfer_agent_psnr=9.0, background_psnr=20.0)
    results = {0: {("full", 200): _cells(transfer_agent_psnr=11.0),
                   ("vace_finetuned", 200): _cells(transfer_agent_psnr=10.0),
                   ("vace_reference", 40): cells, ("vace_reference", 200): cells}}
    spec = _spec(slugs=("full", "vace_finetuned", "vace_reference"))
    rows = R.table(results, spec).splitlines()
    assert sum(r.startswith("| VACE + reference image (no training) | 0 |") for r in rows) == 1  # one row
    assert "| 9.00 |" in rows[-1] and "| 20.00 |" in rows[-1]
    margins = R.margins(results, spec)
    assert "- transfer agent PSNR at step 200, full minus VACE + reference image: seed 0 +2.00" in margins
    assert "- transfer agent PSNR at step 200, FM only minus VACE + reference image: seed 0 +1.00" in margins


def test_the_cells_are_read_from_an_evaluation():
    from bench.measure import baseline_cells_of, cells_of

    metrics = dict(disentanglement=dict(probes={"task_from_z_task": {"accuracy": 0.9}}, mean_abs_cross_correlation=0.05,
                                        club_bound=0.01),
                   reconstruction=dict(psnr=12.0, ssim=0.3), conditioning=dict(cond_ratio=0.8),
                   cross_embodiment=dict(swap_change_inside_mask=0.6, swap_change_outside_mask=0.5,
                                         counterpart=dict(agent_psnr=11.0, agent_ssim=0.2, psnr=12.5,
                                                          references=dict(own=dict(agent_psnr=10.5))),
                                         transfer_probe=dict(target_accuracy=0.75)))
    cells = cells_of(metrics)
    assert set(cells) == set(R.COLUMNS)
    assert cells["task_from_z_task"] == 0.9 and cells["embodiment_from_z_task"] is None and cells["lpips"] is None
    assert (cells["transfer_agent_psnr"], cells["transfer_agent_ssim"], cells["swap_in"]) == (11.0, 0.2, 0.6)
    assert (cells["own_agent_psnr"], cells["transfer_probe"]) == (10.5, 0.75)
    metrics["cross_embodiment"]["vace_baseline"] = dict(background=dict(psnr=20.0), counterpart=dict(
        agent_psnr=9.0, agent_ssim=0.1, psnr=11.0, by_target={"gripper_black": dict(agent_psnr=8.0)}))
    base = baseline_cells_of(metrics, "gripper_black")
    assert set(base) == set(R.COLUMNS) and base["task_from_z_task"] is None  # nothing trained, nothing probed
    assert (base["transfer_agent_psnr"], base["novel_agent_psnr"], base["background_psnr"]) == (9.0, 8.0, 20.0)


def _claim(**kw):
    return dict(dict(name="L_dis lowers the leak", cell="embodiment_from_z_task", step=40, a="no_disentangle", b="full",
                     margin=0.15, share=0.5), **kw)


LABELS = {slug: v.label for slug, v in CATALOGUE.variants.items()}


def test_a_claim_holds_on_a_share_of_each_seed_group_and_the_report_names_them():
    results = {s: {("full", 40): _cells(embodiment_from_z_task=0.30),
                   ("no_disentangle", 40): _cells(embodiment_from_z_task=v)}
               for s, v in ((0, 0.60), (1, 0.40), (7, 0.50), (8, 0.31))}
    tuning, held = C.check(results, [_claim()], {"tuning": (0, 1), "held-out": (7, 8)})
    assert (tuning["group"], tuning["held"], tuning["holds"]) == ("tuning", [0], True)  # 1 of 2 >= 50%
    assert (held["group"], held["held"], held["holds"]) == ("held-out", [7], True)
    assert held["diffs"][8] == pytest.approx(0.01)
    strict = C.check(results, [_claim(share=1.0)], {"tuning": (0, 1), "held-out": ()})
    assert len(strict) == 1 and not strict[0]["holds"]
    text = C.report([tuning, held], command="python -m bench.ablations --check", note="tiny", labels=LABELS)
    assert "| L_dis lowers the leak (w/o L_disentangle minus full objective) | tuning |" in text
    assert "1 of 2 | 50% | holds | 0: +0.30, 1: +0.10 |" in text and "- commit: " in text
    missing = C.check({0: {("full", 40): _cells()}}, [_claim()], {"tuning": (0,)})
    assert missing[0]["measured"] == [] and not missing[0]["holds"]  # a variant that did not run proves nothing


def test_the_shipped_claims_file_loads_against_the_default_benchmark():
    claims = C.load(ROOT / "bench" / "claims.yaml", _spec(slugs=tuple(CATALOGUE.variants)))
    assert claims and all(c["a"] != c["b"] for c in claims)


def test_a_claim_this_run_leaves_out_is_reported_not_run_and_a_file_with_none_it_measures_is_refused(tmp_path):
    spec = _spec(steps=(200,), slugs=("full", "vace_finetuned"))
    runnable = _claim(name="table 2", cell="transfer_probe", step=200, a="full", b="vace_finetuned", margin=0.0)
    path = tmp_path / "claims.yaml"
    path.write_text(yaml.safe_dump({"claims": [_claim(), _claim(step=200), runnable]}))
    loaded = C.load(path, spec)
    assert [c["not_run"] for c in loaded] == [
        "variant no_disentangle not among --variants; step 40 not among --steps",
        "variant no_disentangle not among --variants", None]
    results = {0: {("full", 200): _cells(transfer_probe=0.5), ("vace_finetuned", 200): _cells(transfer_probe=0.4)}}
    verdicts = C.check(results, loaded, {"tuning": (0,), "held-out": ()})
    assert [v["holds"] for v in verdicts] == [None, None, True]  # not run is neither held nor failed
    text = C.report(verdicts, command="python -m bench.ablations --check", note="tiny", labels=LABELS)
    assert "| not run (variant no_disentangle not among --variants) |" in text
    path.write_text(yaml.safe_dump({"claims": [_claim(), _claim(step=200)]}))
    with pytest.raises(ValueError, match="this run measures none of its claims"):
        C.load(path, spec)


@pytest.mark.parametrize("edit, what", [(dict(cell="nope"), "cell 'nope'"), (dict(step=0), "step 0"),
                                        (dict(a="nope"), "variant 'nope'"), (dict(share=0), "share 0"),
                                        (dict(extra=1), "needs exactly the keys")])
def test_a_bad_claim_is_refused_naming_the_file_and_the_claim(tmp_path, capsys, edit, what):
    claims = tmp_path / "claims.yaml"
    claims.write_text(yaml.safe_dump({"claims": [_claim(), _claim(**edit)]}))
    with pytest.raises(SystemExit) as exc:
        A.main(["--out", str(tmp_path / "out"), "--backbone", "tiny", "--variants", "full,no_disentangle",
                "--check", str(claims)])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and len(err.splitlines()) == 1
    assert f"{claims}, claim 2: " in err and what in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, what", [(["--seeds", "0,0"], "--seeds"), (["--seeds", "0,x"], "--seeds"),
                                        (["--steps", "200,40"], "--steps"),
                                        (["--seeds", "0,1", "--held-out-seeds", "1"], "--held-out-seeds"),
                                        (["--variants", "full,nope"], "--variants"), (["--jobs", "0"], "--jobs")])
def test_bad_arguments_are_refused_in_one_line(tmp_path, capsys, argv, what):
    with pytest.raises(SystemExit) as exc:
        A.main(["--out", str(tmp_path / "out"), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and what in err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_the_variants_file_is_the_one_source_of_the_variants_and_departures():
    from core.config import Config
    from core.config_io import load_config

    def config(overrides):
        return load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), *overrides])

    base = config([])
    v = CATALOGUE.variants
    for d in CATALOGUE.departures:
        assert config(v[f"paper_{d.name}"].overrides) != base, d.name  # each `set` parses, changes something
    everything = config(v["paper_form"].overrides)
    c = everything.club
    assert (c.estimator_steps, c.standardize, c.hinge) == (1, False, False)
    assert (everything.loss.contrast, everything.loss.temperature) == ("infonce", 1.0)
    assert everything.optim.group_settings("gate") == (1.0, everything.optim.weight_decay)  # as every other group
    # The paper's ablations are the users' configs: the variant's settings are the config file's own.
    weights = ["model.pretrained=/models/wan", "model.image_encoder=/models/clip", "data.shards=/data"]  # required
    for slug in ("no_disentangle", "no_contrast", "vace_finetuned"):
        ph2d = load_config(Config, ["--config", str(ROOT / "configs" / "ablations" / f"{slug}.yaml"), *weights])
        assert load_config(Config, ["--config", str(ROOT / "configs" / "ph2d.yaml"), *weights, *v[slug].overrides,
                                    f"train.name={ph2d.train.name}"]) == ph2d
    assert CATALOGUE.ablations == ("full", "no_disentangle", "no_contrast", "vace_finetuned", "vace_reference")
    assert not (ROOT / "bench" / "departures.yaml").exists()


def test_the_departures_table_gives_paper_minus_default_per_departure():
    results = {s: {("full", 200): _cells(task_from_z_task=0.8, transfer_probe=0.3),
                   ("paper_hinge", 200): _cells(task_from_z_task=0.6 + s / 10, transfer_probe=0.3)} for s in (0, 1, 2)}
    lines = R.departures_table(results, _spec(steps=(200,), slugs=("full", "paper_hinge"))).splitlines()
    assert len(lines) == 3 and lines[2].startswith("| hinge | the bound itself | club.hinge=true")
    assert "`club.hinge=false`" in lines[2] and "| -0.10 (0 of 3 higher) |" in lines[2]
    assert "| +0.00 (0 of 3 higher) |" in lines[2]
    assert R.departures_table(results, _spec(steps=(200,), slugs=("full",))) == ""


def test_a_cells_versions_name_the_kernels_torch_runs_on():
    """The same code and data train to other weights on another CPU's kernels: the key holds them."""
    import torch

    from bench.keys import versions

    found = versions()
    assert found["kernels"].startswith(f"cpu {torch.backends.cpu.get_cpu_capability()}, ") and found["torch"]


def test_a_digest_of_the_code_ignores_comments_docstrings_and_config_defaults_but_not_code(tmp_path):
    for package in ("core", "train"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    before = keys.code_digests(["train.losses", "core.config"], tmp_path)
    losses = tmp_path / "train" / "losses.py"
    text = losses.read_text()
    losses.write_text('"""Another docstring."""\n# a comment\n'
                      + text.split('"""', 2)[2].replace("\n\n\n", "\n\n\n# x\n", 1))
    config = tmp_path / "core" / "config.py"
    config.write_text(config.read_text().replace('margin: float = doc(0.2,', 'margin: float = doc(0.3,'))
    assert keys.code_digests(["train.losses", "core.config"], tmp_path) == before
    losses.write_text(text.replace("def ", "def _unused():\n    return 1\n\n\ndef ", 1))
    assert keys.changed_modules(before, keys.code_digests(["train.losses", "core.config"], tmp_path)) == \
        ["train.losses"]
    assert {"core", "core.config", "model.club", "train"} <= set(keys.closure(["train.objective"]))  # and its parents


# --------------------------------------------------------------------------- the cache, by runs of the command

PACKAGE = ("core", "model", "data", "checkpoints", "inference", "evaluation", "train", "bench", "configs")
TINY = ["--backbone", "tiny", "--clips", "8", "--held-out", "8", "--frames", "5", "--size", "16", "--batch-size", "4",
        "--steps", "1", "--swap-clips", "2", "--sample-steps", "1", "--jobs", "1"]


def _copy_package(root: Path) -> Path:
    for name in PACKAGE:
        shutil.copytree(ROOT / name, root / name, ignore=shutil.ignore_patterns("__pycache__", "synthetic-backbone"))
    return root


def _bench(root: Path, out: Path, *extra) -> tuple[dict, str]:
    """python -m bench.ablations in the copy at `root`: ({cell: computed / reused}, stdout)."""
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-m", "bench.ablations", "--out", str(out), *TINY, *extra], cwd=root,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    counts = re.search(r"cells: (\d+) reused, (\d+) computed", done.stdout)
    computed = re.findall(r"computed (\S+)@\d+ \(seed (\d+)\)", done.stdout)
    return dict(reused=int(counts[1]), computed=sorted(f"{v}/{s}" for v, s in computed)), done.stdout


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new, 1))


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_a_cell_is_computed_again_exactly_when_something_it_consumed_changed(tmp_path):
    """On a copy of the package (about 3 min here): a rerun computes nothing; comments and docstrings anywhere
    change nothing; one variant's settings retrain that variant alone; a default its resolved config does not hold
    (a CLUB hinge setting, for FM only) leaves it alone while the variant that uses it retrains; other training data
    retrains every trained variant; an evaluation setting evaluates again without training."""
    root = _copy_package(tmp_path / "package")
    out = tmp_path / "out"
    variants = ["--variants", "vace_finetuned,no_contrast"]
    first, _ = _bench(root, out, *variants)
    assert first == dict(reused=0, computed=["no_contrast/0", "vace_finetuned/0"])
    assert _bench(root, out, *variants)[0] == dict(reused=2, computed=[])
    # Comments and docstrings, in the trainer's code, the evaluation's and the benchmark's own, and in a module the
    # cells do not import at all.
    _edit(root / "train" / "objective.py", '"""The training objective',
          '"""What the model learns from: the training objective')
    _edit(root / "train" / "objective.py", "\nclass Objective:", "\n# the losses of a micro-batch\nclass Objective:")
    _edit(root / "evaluation" / "evaluate.py", "def mask_features(", "# the agent mask's shape\ndef mask_features(")
    _edit(root / "bench" / "fit.py", '"""A cell\'s training half', '"""The training half of a cell')
    _edit(root / "data" / "ingest" / "egodex.py", "\nimport ", "\n# a comment\nimport ")
    assert _bench(root, out, *variants)[0] == dict(reused=2, computed=[])
    # One variant's settings (no_contrast's are its config file's, configs/ablations/no_contrast.yaml).
    _edit(root / "configs" / "ablations" / "no_contrast.yaml", "loss:\n", "optim:\n  lr: 2.0e-4\nloss:\n")
    changed, text = _bench(root, out, *variants)
    assert changed == dict(reused=1, computed=["no_contrast/0"]) and "training.config.optim.lr" in text
    # A default only the variants with L_disentangle hold: FM only (loss.lambda_dis=0) keeps its cell.
    _edit(root / "core" / "config.py", "margin: float = doc(0.2,", "margin: float = doc(0.3,")
    assert _bench(root, out, *variants)[0] == dict(reused=1, computed=["no_contrast/0"])
    # Other training data: every trained variant again.
    more, _ = _bench(root, out, *variants, "--clips", "10")
    assert more == dict(reused=0, computed=["no_contrast/0", "vace_finetuned/0"])
    # An evaluation setting: evaluated again, not trained (the run's export is the cell's training).
    export = out / "runs" / "seed-0" / "vace_finetuned" / "export" / "model.safetensors"
    stamp = export.stat().st_mtime_ns
    again, text = _bench(root, out, *variants, "--clips", "10", "--swap-clips", "3")
    assert again["computed"] == ["no_contrast/0", "vace_finetuned/0"] and "evaluation.settings.swap_clips" in text
    assert export.stat().st_mtime_ns == stamp


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_runs_made_apart_merge_into_the_run_made_at_once(tmp_path, capsys):
    """Two seeds run into two folders, and at once into a third (about 2 min here, loaded): the merge's tables equal
    the run at once's; folders with other settings are refused."""
    root = _copy_package(tmp_path / "package")
    common = ["--variants", "vace_finetuned,vace_reference"]
    _bench(root, tmp_path / "a", *common, "--seeds", "0")
    _bench(root, tmp_path / "b", *common, "--seeds", "", "--held-out-seeds", "1")
    at_once, _ = _bench(root, tmp_path / "c", *common, "--seeds", "0", "--held-out-seeds", "1")
    assert at_once["computed"] == ["vace_finetuned/0", "vace_finetuned/1", "vace_reference/0", "vace_reference/1"]
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    merge = subprocess.run([sys.executable, "-m", "bench.ablations", "--merge", str(tmp_path / "a"),
                            str(tmp_path / "b"), "--out", str(tmp_path / "m")],
                           cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert merge.returncode == 0, merge.stderr[-2000:]
    assert "cells: 4 reused, 0 computed" in merge.stdout
    table = lambda d: (d / "table.md").read_text()  # noqa: E731
    assert table(tmp_path / "m") == table(tmp_path / "c")
    assert "Held-out seeds 1:" in table(tmp_path / "m")
    _bench(root, tmp_path / "d", *common, "--seeds", "2", "--clips", "10")
    refused = subprocess.run([sys.executable, "-m", "bench.ablations", "--merge", str(tmp_path / "a"),
                              str(tmp_path / "d"), "--out", str(tmp_path / "n")], cwd=root, env=env,
                             capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and "ran other settings or data (clips)" in refused.stderr


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in state  # a zombie waiting for init to reap it has ended


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads process states from /proc")
def test_a_worker_ends_itself_when_the_benchmark_is_killed(tmp_path):
    """`--jobs N` workers train on after their parent is killed unless they watch it: bench.run gives each worker
    `exit_with(parent)`, which ends it within a second or two of the parent's death."""
    parent = subprocess.Popen([sys.executable, "-c", (
        "import os, subprocess, sys, time\n"
        "child = subprocess.Popen([sys.executable, '-c', 'import os, sys, time\\n"
        "from bench.run import exit_with\\nexit_with(int(sys.argv[1]))\\n"
        "print(os.getpid(), flush=True)\\ntime.sleep(120)', str(os.getpid())], stdout=subprocess.PIPE, text=True)\n"
        "print(child.stdout.readline().strip(), flush=True)\ntime.sleep(120)\n")],
        cwd=ROOT, stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())  # printed once the worker watches its parent
    assert _alive(worker)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 20
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(worker)


def test_results_json_holds_what_a_merge_reads_back(tmp_path):
    """The record a --merge reads: the spec, the data's digests, the cache (a folder without them is refused)."""
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "results.json").write_text(json.dumps(dict(results={})))
    with pytest.raises(ValueError, match="is not a benchmark's results"):
        A.merged([str(tmp_path / "x")], out=tmp_path / "m", catalogue=CATALOGUE, check=None)
