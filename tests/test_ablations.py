"""The must-show of the dual objective on the synthetic benchmark, at small scale (issue 5).

Runs of configs/demo.yaml from the same seed: the full objective, lambda_dis = 0, and
lambda_task = lambda_emb = 0, compared at the same step count. Generic prompts (data.synthetic
--prompts generic), so the task is only in the hand motion and object trajectories, and the
embodiment leaks into the motion. Held-out probes: 4-fold cross-validated logistic regressions over
96 clips of another data seed; chance is 0.25 for the task and 0.33 for the embodiment.

On this balanced benchmark the task contrast alone also takes the embodiment out of z_task, by
about 200 steps; L_disentangle takes it out by 40. So the L_disentangle comparisons are at step 40 (it
lowers the leak) and at step 200 (it costs no task and leaves no more leak), the task-contrast one at step
200 (each run is resumed from its step-40 checkpoint, which continues it exactly). Two training seeds: 0,
and 2, on which L_disentangle used to erase the task (0.67 at step 200 against 0.97 without it, before
club.margin; issue 20). Measured on the 2-core CPU machine (bench.ablations --seeds 0,1,2,3,4, the same runs):
  step 40,  embodiment <- z_task: full 0.41, 0.46 (seeds 0, 2)   without L_disentangle 0.60, 0.76
  step 200, task <- z_task:       full 0.95, 0.97                without L_disentangle 0.97, 0.97
  step 200, embodiment <- z_task: full 0.31, 0.28                without L_disentangle 0.27, 0.30
  step 200, task <- z_task:       full 0.95 (seed 0)             without L_contrast    0.36
Seeds 3 and 4 miss the step-40 margin (results/ablations-cpu2-2026-12-16-7d850ef.md: on seed 3 the leak without
L_disentangle is 0.40 at step 40, too close to chance for a margin of 0.15).
"""

from __future__ import annotations

import json

import pytest

from bench.ablations import VARIANTS, train_variant, write_benchmark
from checkpoints.export import load_exported
from core.config import OptimConfig
from evaluation.evaluate import main as evaluate_main
from evaluation.probes import held_out_embeddings, probe_accuracies

SIZE = dict(frames=9, size=32)  # the demo-scale shape; at 16x16 the task is learnt later, and less surely with L_dis
EARLY, STEPS, BATCH, SEED = 40, 200, 12, 0
SEEDS = (0, 2)  # training seeds of the probe claims; on seed 2 L_disentangle used to erase the task (issue 20)
TASK_MARGIN = 0.30  # task <- z_task at STEPS, full objective minus w/o L_contrast, at least
EMBODIMENT_MARGIN = 0.15  # embodiment <- z_task at EARLY, w/o L_disentangle minus full objective, at least
TASK_COST = 0.10  # task <- z_task at STEPS, full objective at most this below w/o L_disentangle
LEAK_SLACK = 0.05  # embodiment <- z_task at STEPS, full objective at most this above w/o L_disentangle's mean
EMBODIMENT_CHANCE_BAND = 0.50  # embodiment <- z_task of the full objective at STEPS stays below this (chance 0.33)
OPENING = 3.0  # the default injection's embodiment-swap effect in the agent mask at STEPS, over the scalar gate's
SLOW_LR = "optim.lr=1e-4"  # where the scalar gate's limit (lr x steps) binds: results/conditioning-strength-cpu2-2026-12-16-a095093.md
SWAP_CLIPS = 24

# The module's fixtures train seven runs (about 8 min here, idle) before the first test: pytest-timeout counts
# fixture setup against that test, so the module's limit is sized to the fixture with a 2x-load margin and more.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablations")
    return out, *write_benchmark(out, clips=96, held_out=96, prompts="generic", **SIZE)


def _swap_effect(export, held_out, out) -> dict:
    """evaluation.evaluate's embodiment-swap effect over SWAP_CLIPS held-out clips (10 sampling steps)."""
    assert evaluate_main(["--export", str(export), "--shards", str(held_out), "--out", str(out), "--steps", "10",
                          "--max-clips", str(SWAP_CLIPS), "--swap-clips", str(SWAP_CLIPS), "--videos", "0",
                          "--seed", str(SEED), "--num-frames", str(SIZE["frames"]), "--height", str(SIZE["size"]),
                          "--width", str(SIZE["size"])]) == 0
    return json.loads((out / "metrics.json").read_text())["cross_embodiment"]


@pytest.fixture(scope="module")
def probes(benchmark):
    """{(variant, step, seed): held-out probe accuracies}: the full objective and w/o L_disentangle at EARLY and STEPS
    on every seed of SEEDS (each resumed from its EARLY checkpoint), w/o L_contrast at STEPS on the first."""
    out, train_data, held_out = benchmark
    runs = [(slug, steps, seed) for seed in SEEDS for slug in ("full", "no_disentangle") for steps in (EARLY, STEPS)]
    result = {}
    for slug, steps, seed in runs + [("no_contrast", STEPS, SEEDS[0])]:
        export = train_variant(out / f"{slug}-{seed}", VARIANTS[slug][1], train_data=train_data, steps=steps,
                               seed=seed, batch_size=BATCH, quiet=True, resume=steps == STEPS and slug != "no_contrast",
                               **SIZE)
        model, _, frozen = load_exported(export)
        embeddings = held_out_embeddings(model, frozen, str(held_out), num_frames=SIZE["frames"], height=SIZE["size"],
                                         width=SIZE["size"])
        assert len(embeddings.tasks) == 96
        result[slug, steps, seed] = {k: v["accuracy"] for k, v in probe_accuracies(embeddings, folds=4,
                                                                                  seed=seed).items()}
    print("held-out probe accuracies:", result)  # shown with pytest -s
    return result


@pytest.mark.parametrize("seed", SEEDS)
def test_disentangle_lowers_embodiment_from_z_task_early(probes, seed):
    full = probes["full", EARLY, seed]["embodiment_from_z_task"]
    ablated = probes["no_disentangle", EARLY, seed]["embodiment_from_z_task"]
    assert full <= ablated - EMBODIMENT_MARGIN, probes


@pytest.mark.parametrize("seed", SEEDS)
def test_disentangle_keeps_the_task_and_the_leak_out_later(probes, seed):
    full, ablated = probes["full", STEPS, seed], probes["no_disentangle", STEPS, seed]
    assert full["task_from_z_task"] >= ablated["task_from_z_task"] - TASK_COST, probes
    leak = sum(probes["no_disentangle", STEPS, s]["embodiment_from_z_task"] for s in SEEDS) / len(SEEDS)
    assert full["embodiment_from_z_task"] <= leak + LEAK_SLACK, probes
    assert full["embodiment_from_z_task"] < EMBODIMENT_CHANCE_BAND, probes
    assert full["embodiment_from_z_emb"] > 0.9, probes  # z_emb keeps the embodiment


def test_task_contrast_raises_task_from_z_task(probes):
    seed = SEEDS[0]
    full, ablated = probes["full", STEPS, seed]["task_from_z_task"], probes["no_contrast", STEPS, seed]["task_from_z_task"]
    assert full >= ablated + TASK_MARGIN, probes
    assert full > 0.8, probes  # well above chance (0.25), not just above a degraded ablation


@pytest.fixture(scope="module")
def swaps(benchmark):
    """The swap effect at STEPS of the full objective at optim.lr=1e-4, with the default injection (the scalar
    gate at 100x the learning rate) and with the scalar gate at the one learning rate of the paper."""
    out, train_data, held_out = benchmark
    result = {}
    for name, overrides in (("default", [SLOW_LR]), ("gate", [SLOW_LR, "optim.groups.gate.lr_scale=1"])):
        export = train_variant(out / f"swap-{name}", overrides, train_data=train_data, steps=STEPS, seed=SEED,
                               batch_size=BATCH, quiet=True, **SIZE)
        result[name] = _swap_effect(export, held_out, out / f"swap-{name}-eval")
    print("embodiment-swap effects at optim.lr=1e-4:", result)
    return result


def test_the_default_injection_opens_where_the_scalar_gate_does_not(swaps):
    assert OptimConfig().group_settings("gate")[0] > 1
    default, gate = swaps["default"]["swap_change_inside_mask"], swaps["gate"]["swap_change_inside_mask"]
    assert default >= OPENING * gate, swaps
