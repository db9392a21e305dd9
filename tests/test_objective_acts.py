"""Each term of the objective acts where it should (the alarm for a term that silently stops acting).

The research claims (which objective gives better edits, on how many seeds) are benchmarks, not tests:
`python -m bench.ablations --check` (results/). Here, on the real model at the tiny preset:

- each term's own gradient reaches the encoder it trains and leaves alone what it must not touch;
- the objective adds lambda_dis x the CLUB bound on the steps it applies, and nothing with lambda_dis = 0 (the
  gradient itself, not a flag);
- the task contrast trains the task encoder to separate the tasks of held-out clips from the motion and object
  trajectories (generic prompts), with thresholds that held on every encoder seed tried (TASK_SEPARATION).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from core.config import Config
from core.config_io import load_config
from train import losses
from train.trainer import Trainer

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _cfg(shards, out, *extra) -> Config:
    return load_config(Config, ["--config", str(ROOT / "configs" / "demo.yaml"), f"data.shards={shards}",
                                "data.num_frames=5", "data.height=32", "data.width=32", "data.batch_size=12",
                                "logging.progress=false", f"train.output_dir={out}", "club.hinge=false", *extra])


def _terms(trainer: Trainer, batch: dict | None = None) -> dict[str, torch.Tensor]:
    """The objective's terms on one batch (the stream's first by default), with their graphs (what
    Objective.losses adds up)."""
    s = trainer.stepper
    batch = batch if batch is not None else next(iter(trainer.stream))
    inputs = s.frozen.inputs(batch, s.device)
    latents = inputs.pop("latents")
    noise, sigmas = s.objective.noise_and_sigmas(latents, step=0, micro=0)
    out = s.model(latents=losses.add_noise(latents, noise, sigmas), timestep=sigmas * 1000, **inputs)
    tasks, embodiments = batch["task_label"], batch["embodiment_label"]
    t = trainer.cfg.loss.temperature
    return dict(out=out, batch=batch, latents=latents, noise=noise,
                fm=losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise)),
                task=losses.supcon_loss(out.z_task, tasks, temperature=t),
                emb=losses.supcon_loss(out.z_emb, embodiments, temperature=t),
                dis=s.objective.club.bound(out.z_task, out.z_emb))


def _grad_norms(loss: torch.Tensor, modules: dict[str, torch.nn.Module]) -> dict[str, float]:
    params = {name: [p for p in m.parameters() if p.requires_grad] for name, m in modules.items()}
    flat = [p for ps in params.values() for p in ps]
    grads = torch.autograd.grad(loss, flat, retain_graph=True, allow_unused=True)
    out, i = {}, 0
    for name, ps in params.items():
        gs = grads[i:i + len(ps)]
        i += len(ps)
        out[name] = sum(float(g.norm()) ** 2 for g in gs if g is not None) ** 0.5
    return out


@pytest.fixture(scope="module")
def trainer(tiny_shards, tmp_path_factory):
    trainer = Trainer(_cfg(tiny_shards, tmp_path_factory.mktemp("acts") / "run"))
    yield trainer
    trainer.close()


def test_each_term_trains_its_own_encoder_and_leaves_the_other(trainer):
    terms = _terms(trainer)
    model = trainer.model
    modules = dict(task_encoder=model.task_encoder, embodiment_encoder=model.embodiment_encoder,
                   adapter=model.vace_blocks, estimator=trainer.club)
    fm, task, emb, dis = (_grad_norms(terms[k], modules) for k in ("fm", "task", "emb", "dis"))
    assert fm["adapter"] > 0 and fm["estimator"] == 0
    assert task["task_encoder"] > 0 and task["embodiment_encoder"] == 0 and task["adapter"] == 0
    assert emb["embodiment_encoder"] > 0 and emb["task_encoder"] == 0 and emb["adapter"] == 0
    # The bound pushes both embeddings and never the estimator (it learns from its own loss, on detached inputs).
    assert dis["task_encoder"] > 0 and dis["embodiment_encoder"] > 0 and dis["estimator"] == 0


@pytest.mark.parametrize("lambda_dis", [0.0, 1.0])
def test_the_objective_adds_the_bound_exactly_when_it_applies(tiny_shards, tmp_path, lambda_dis):
    trainer = Trainer(_cfg(tiny_shards, tmp_path / "run", f"loss.lambda_dis={lambda_dis}"))
    try:
        terms = _terms(trainer)
        objective, lc = trainer.stepper.objective, trainer.cfg.loss
        applies = objective.applies_disentangle(0)
        assert applies == (lambda_dis > 0)
        _, loss = objective.losses(terms["out"], latents=terms["latents"], noise=terms["noise"], batch=terms["batch"],
                                   apply_dis=applies)
        without = terms["fm"] + lc.lambda_task * terms["task"] + lc.lambda_emb * terms["emb"]
        params = [p for p in trainer.model.task_encoder.parameters()]

        def grad(x):
            return torch.cat([g.flatten() for g in torch.autograd.grad(x, params, retain_graph=True)])

        added, bound = grad(loss) - grad(without), grad(lambda_dis * terms["dis"])
        scale = float(grad(without).norm())
        if lambda_dis == 0:  # equal up to float32 rounding of the same sums
            assert float(added.norm()) <= 1e-5 * scale
        else:
            assert float(bound.norm()) > 1e-3 * scale
            assert torch.allclose(added, bound, rtol=1e-4, atol=1e-6 * scale)
        assert not objective.applies_disentangle(1)  # only every club.main_every steps
    finally:
        trainer.close()


# The task contrast alone trains the task encoder to separate the tasks of held-out clips, from generic prompts
# (the task is only in the motion and object trajectories): top-1 of z_task over 48 held-out clips (4 tasks),
# after STEPS full-batch AdamW steps on 48 training clips. Measured on the 2-core CPU machine over encoder seeds
# 0-9: untrained 0.29-0.40; trained 0.85-0.94 on nine seeds and 0.62 on one (seed 2, also 0.65 on its training
# clips: a slower start, not a failure to act). The thresholds leave that seed room; a term that stops acting
# stays at the untrained level.
TASK_SEPARATION, TASK_GAIN, STEPS = 0.5, 0.2, 200


def _clips(frozen, seed: int, n: int = 48):
    from data.synthetic.world import TASKS, render_clip

    names = [t.name for t in TASKS]
    clips = [render_clip(index=i, seed=seed, frames=9, height=16, width=16, fps=15.0, image_size=32,
                         prompts="generic") for i in range(n)]
    with torch.no_grad():
        text, mask = frozen.encode_text([c.meta["prompt"] for c in clips])
    inputs = dict(text_features=text, text_mask=mask, motion=torch.tensor(np.stack([c.motion for c in clips])),
                  objects=torch.tensor(np.stack([c.objects for c in clips])))
    return inputs, torch.tensor([names.index(c.meta["task"]) for c in clips])


def test_the_task_contrast_separates_the_tasks_of_held_out_clips(trainer):
    from model.encoders import TaskEncoder

    frozen, cfg = trainer.frozen, trainer.cfg
    (train_x, train_y), (held_x, held_y) = _clips(frozen, 0), _clips(frozen, 1)
    torch.manual_seed(0)
    encoder = TaskEncoder(text_dim=frozen.text_dim, width=cfg.model.embed_dim, num_heads=cfg.model.encoder_heads)

    def top1() -> float:
        with torch.no_grad():
            hits, anchors = losses.contrastive_top1(encoder(**held_x), held_y)
        return float(hits / anchors)

    untrained = top1()
    opt = torch.optim.AdamW(encoder.parameters(), lr=1e-3)
    for _ in range(STEPS):
        loss = losses.supcon_loss(encoder(**train_x), train_y, temperature=cfg.loss.temperature)
        opt.zero_grad()
        loss.backward()
        opt.step()
    trained = top1()
    assert trained >= TASK_SEPARATION and trained >= untrained + TASK_GAIN, (untrained, trained)
