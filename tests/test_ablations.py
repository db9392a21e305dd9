"""The must-show of the dual objective on the synthetic benchmark, at small scale (issue 5).

Three runs of configs/demo.yaml from the same seed for the same number of steps: the full objective,
lambda_dis = 0, and lambda_task = lambda_emb = 0. Generic prompts (data.synthetic --prompts generic), so
the task is only in the hand motion and object trajectories, and the embodiment leaks into the motion.
Held-out probes: 4-fold cross-validated logistic regressions over 96 clips of another data seed.

Measured on the 2-core CPU machine (seed 0; seeds 1 and 2 in parentheses), 150 steps of 12:
  task <- z_task:       full 0.93 (0.95, 0.96)   without L_contrast 0.23 (0.23, 0.31)
  embodiment <- z_task: full 0.36 (0.45, 0.39)   without L_disentangle 0.36 (0.21, 0.29)
The task contrast's effect is large; the disentanglement term's is not there (README, "Evaluation").
"""

from __future__ import annotations

import pytest

from checkpoints.export import load_exported
from evaluation.ablations import VARIANTS, train_variant, write_benchmark
from evaluation.probes import held_out_embeddings, probe_accuracies

SIZE = dict(frames=9, size=16)  # the encoders read trajectories, not pixels: 16x16 frames keep the runs short
STEPS, BATCH, SEED = 150, 12, 0
TASK_MARGIN = 0.30  # task <- z_task, full objective minus w/o L_contrast, at least
EMBODIMENT_MARGIN = 0.10  # embodiment <- z_task, w/o L_disentangle minus full objective, at least

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def probes(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablations")
    train_data, held_out = write_benchmark(out, clips=96, held_out=96, prompts="generic", **SIZE)
    result = {}
    for slug in ("full", "no_disentangle", "no_contrast"):
        export = train_variant(out / slug, VARIANTS[slug][1], train_data=train_data, steps=STEPS, seed=SEED,
                               batch_size=BATCH, quiet=True, **SIZE)
        model, _, frozen = load_exported(export)
        embeddings = held_out_embeddings(model, frozen, str(held_out), num_frames=SIZE["frames"], height=SIZE["size"],
                                         width=SIZE["size"])
        assert len(embeddings.tasks) == 96
        result[slug] = {k: v["accuracy"] for k, v in probe_accuracies(embeddings, folds=4, seed=SEED).items()}
    print("held-out probe accuracies:", result)  # shown with pytest -s
    return result


def test_task_contrast_raises_task_from_z_task(probes):
    full, ablated = probes["full"]["task_from_z_task"], probes["no_contrast"]["task_from_z_task"]
    assert full >= ablated + TASK_MARGIN, probes
    assert full > 0.8, probes  # well above chance (0.25), not just above a degraded ablation


def test_embodiment_stays_readable_from_z_emb(probes):
    assert probes["full"]["embodiment_from_z_emb"] > 0.9, probes


@pytest.mark.xfail(strict=True, reason=(
    "L_disentangle does not lower embodiment <- z_task at this scale: the task contrast alone takes it to chance, "
    "and the CLUB estimator trained one step per step on raw z_task stays near a zero bound (README, Evaluation)"))
def test_disentangle_lowers_embodiment_from_z_task(probes):
    full, ablated = probes["full"]["embodiment_from_z_task"], probes["no_disentangle"]["embodiment_from_z_task"]
    assert full <= ablated - EMBODIMENT_MARGIN, probes
