"""The must-show of the dual objective on the synthetic benchmark, at small scale (issue 5).

Runs of configs/demo.yaml from the same seed: the full objective, lambda_dis = 0, and
lambda_task = lambda_emb = 0, compared at the same step count. Generic prompts (data.synthetic
--prompts generic), so the task is only in the hand motion and object trajectories, and the
embodiment leaks into the motion. Held-out probes: 4-fold cross-validated logistic regressions over
96 clips of another data seed; chance is 0.25 for the task and 0.33 for the embodiment.

On this balanced benchmark the task contrast alone also takes the embodiment out of z_task, by
about 200 steps; L_disentangle takes it out by 40. So the L_disentangle comparison is at step 40,
the task-contrast one at step 200 (the full run is resumed from its step-40 checkpoint, which
continues it exactly). Measured on the 2-core CPU machine, seed 0 (seeds 1 and 2 in parentheses):
  step 40,  embodiment <- z_task: full 0.46 (0.34, 0.31)   without L_disentangle 0.71 (0.65, 0.69)
  step 200, task <- z_task:       full 0.91 (0.97, 0.97)   without L_contrast    0.32
  step 200, embodiment <- z_task: full 0.30 (0.18, 0.29)
At 16x16 frames the margins at step 40 held over 5 seeds, but task <- z_task of the full objective
was 0.47 and 0.44 for two of them at step 150 (0.65, 0.61 at 200): L_disentangle delays the task.
"""

from __future__ import annotations

import pytest

from checkpoints.export import load_exported
from bench.ablations import VARIANTS, train_variant, write_benchmark
from evaluation.probes import held_out_embeddings, probe_accuracies

SIZE = dict(frames=9, size=32)  # the demo-scale shape; at 16x16 the task is learnt later, and less surely with L_dis
EARLY, STEPS, BATCH, SEED = 40, 200, 12, 0
TASK_MARGIN = 0.30  # task <- z_task at STEPS, full objective minus w/o L_contrast, at least
EMBODIMENT_MARGIN = 0.15  # embodiment <- z_task at EARLY, w/o L_disentangle minus full objective, at least
EMBODIMENT_CHANCE_BAND = 0.50  # embodiment <- z_task of the full objective at STEPS stays below this (chance 0.33)

# The module's fixture trains four runs (about 2 min here, idle) before its first test: pytest-timeout counts
# fixture setup against that test, so the module's limit is sized to the fixture with a 2x-load margin and more.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]


@pytest.fixture(scope="module")
def probes(tmp_path_factory):
    """{(variant, step): held-out probe accuracies}."""
    out = tmp_path_factory.mktemp("ablations")
    train_data, held_out = write_benchmark(out, clips=96, held_out=96, prompts="generic", **SIZE)
    result = {}
    for slug, steps in (("full", EARLY), ("full", STEPS), ("no_disentangle", EARLY), ("no_contrast", STEPS)):
        export = train_variant(out / slug, VARIANTS[slug][1], train_data=train_data, steps=steps, seed=SEED,
                               batch_size=BATCH, quiet=True, resume=(slug, steps) == ("full", STEPS), **SIZE)
        model, _, frozen = load_exported(export)
        embeddings = held_out_embeddings(model, frozen, str(held_out), num_frames=SIZE["frames"], height=SIZE["size"],
                                         width=SIZE["size"])
        assert len(embeddings.tasks) == 96
        result[slug, steps] = {k: v["accuracy"] for k, v in probe_accuracies(embeddings, folds=4, seed=SEED).items()}
    print("held-out probe accuracies:", result)  # shown with pytest -s
    return result


def test_disentangle_lowers_embodiment_from_z_task(probes):
    full, ablated = probes["full", EARLY]["embodiment_from_z_task"], probes["no_disentangle", EARLY]["embodiment_from_z_task"]
    assert full <= ablated - EMBODIMENT_MARGIN, probes


def test_embodiment_stays_out_of_z_task(probes):
    assert probes["full", STEPS]["embodiment_from_z_task"] < EMBODIMENT_CHANCE_BAND, probes


def test_task_contrast_raises_task_from_z_task(probes):
    full, ablated = probes["full", STEPS]["task_from_z_task"], probes["no_contrast", STEPS]["task_from_z_task"]
    assert full >= ablated + TASK_MARGIN, probes
    assert full > 0.8, probes  # well above chance (0.25), not just above a degraded ablation


def test_embodiment_stays_readable_from_z_emb(probes):
    assert probes["full", STEPS]["embodiment_from_z_emb"] > 0.9, probes
