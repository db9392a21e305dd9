"""What L_disentangle adds to the main loss: the CLUB bound past its null (club.hinge, club.null_margin), past the
constant club.margin, or the bound itself."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from core.config import Config
from core.config_io import load_config
from model.club import CLUBEstimator
from train.objective import Objective

ROOT = Path(__file__).resolve().parents[1]


def _loss_parts(overrides, *, apply_dis=True):
    cfg = load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), *overrides])
    torch.manual_seed(0)
    objective = Objective(cfg, CLUBEstimator(x_dim=8, y_dim=6, hidden_dim=16), device=torch.device("cpu"))
    g = torch.Generator().manual_seed(1)
    z_task = torch.randn(12, 8, generator=g).requires_grad_(True)
    z_emb = (z_task[:, :6] + 0.1 * torch.randn(12, 6, generator=g)).detach()  # z_task knows z_emb: a positive bound
    for _ in range(200):  # the estimator learns q(z_emb | z_task) on this batch
        objective.opt.zero_grad()
        objective.club.learning_loss(z_task, z_emb).backward()
        objective.opt.step()
    latents = torch.randn(12, 4, 2, 2, 2, generator=g)
    out = SimpleNamespace(z_task=z_task, z_emb=z_emb, pred=torch.zeros_like(latents))
    batch = dict(task_label=torch.arange(12) % 4, embodiment_label=torch.arange(12) % 3)
    parts, loss = objective.losses(out, latents=latents, noise=torch.zeros_like(latents), batch=batch,
                                   apply_dis=apply_dis)
    lc = cfg.loss
    rest = parts["loss_fm"] + lc.lambda_task * parts["loss_task_contrast"] + lc.lambda_emb * parts["loss_emb_contrast"]
    return cfg, float(parts["loss_disentangle"]), float(loss.detach() - rest)


@pytest.mark.parametrize("margin", [0.0, 0.2])
def test_the_bound_counts_past_the_margin(margin):
    cfg, bound, added = _loss_parts(["club.null_margin=false", f"club.margin={margin}"])
    assert bound > margin
    assert added == pytest.approx(cfg.loss.lambda_dis * (bound - margin), rel=1e-5)


def test_a_bound_within_the_margin_adds_nothing_and_the_paper_form_adds_the_bound():
    _, bound, added = _loss_parts(["club.null_margin=false", "club.margin=1000"])
    assert bound < 1000 and added == 0
    # the paper's form: no margin
    cfg, bound, added = _loss_parts(["club.hinge=false", "club.null_margin=false", "club.margin=1000"])
    assert added == pytest.approx(cfg.loss.lambda_dis * bound, rel=1e-5)
    assert _loss_parts([], apply_dis=False)[2] == 0  # not a disentangle step


def test_the_null_margin_is_the_bound_on_shuffled_pairs_and_a_real_dependence_passes_it():
    cfg, bound, added = _loss_parts([])  # the default: the null margin
    assert cfg.club.null_margin
    torch.manual_seed(0)
    objective = Objective(cfg, CLUBEstimator(x_dim=8, y_dim=6, hidden_dim=16), device=torch.device("cpu"))
    g = torch.Generator().manual_seed(1)
    z_task = torch.randn(12, 8, generator=g)
    z_emb = z_task[:, :6] + 0.1 * torch.randn(12, 6, generator=g)
    for _ in range(200):
        objective.opt.zero_grad()
        objective.club.learning_loss(z_task, z_emb).backward()
        objective.opt.step()
    null = objective.null_margin(z_task, z_emb, step=3, micro=0)
    assert torch.equal(null, objective.null_margin(z_task, z_emb, step=3, micro=0))  # from (seed, step, micro)
    assert not torch.equal(null, objective.null_margin(z_task, z_emb, step=4, micro=0))
    true_bound = float(objective.club.bound(z_task, z_emb))
    assert float(null) < 0.5 * true_bound  # shuffled pairs share nothing: far below the dependent batch's bound
    assert bound > 0 and 0 < added < cfg.loss.lambda_dis * bound  # the hinge at the batch's own null, not at 0.2


@pytest.mark.slow
def test_the_settings_it_calls_inert_change_nothing(tiny_shards, tmp_path):
    """What inert_settings names (the benchmark leaves them out of a cell's key) trains the same weights, the
    estimator's and both optimizers' states included, when changed: the hinge's settings with loss.lambda_dis=0,
    the contrasts' form with both contrastive weights 0 (about 20 s here)."""
    from core.config_io import to_dict
    from tests.run_checks import final_state
    from train.objective import inert_settings
    from train.trainer import train

    root = Path(__file__).resolve().parents[1]
    base = ["--config", str(root / "configs" / "demo.yaml"), f"data.shards={tiny_shards}", "data.num_frames=5",
            "data.height=32", "data.width=32", "data.batch_size=6", "train.max_steps=3", "club.main_every=1",
            "loss.lambda_dis=0", "loss.lambda_task=0", "loss.lambda_emb=0"]
    cfg = load_config(Config, base)
    assert set(inert_settings(cfg)) == {"club.hinge", "club.margin", "club.null_margin", "club.main_every",
                                        "loss.contrast", "loss.temperature"}
    changed = ["club.hinge=false", "club.margin=0.5", "club.null_margin=false", "club.main_every=2",
               "loss.contrast=infonce", "loss.temperature=0.5"]
    assert all(to_dict(load_config(Config, base + [c])) != to_dict(cfg) for c in changed)
    runs = {}
    for name, extra in (("default", []), ("changed", changed)):
        train(load_config(Config, base + extra + [f"train.output_dir={tmp_path / name}"]))
        runs[name] = final_state(tmp_path / name, 3)
    a, b = runs["default"], runs["changed"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert inert_settings(load_config(Config, base[:-3])) == {}  # the full objective: every setting acts
