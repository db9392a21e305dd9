"""The training objective (docs/architecture.md, "Objective") and the CLUB estimator's own optimisation, as one unit.

    L = L_FM + lambda_task * L_task_contrast + lambda_emb * L_emb_contrast  [+ lambda_dis * L_disentangle]

L_disentangle (the CLUB bound through the estimator as it stands at the start of the step, past the bound's null
with club.hinge and club.null_margin, or past club.margin) joins on steps 0, club.main_every, 2 * club.main_every,
...; the contrastive losses and the bound see the global batch
(all ranks' embeddings, gathered with gradient). The estimator learns q(z_emb | z_task) from the step's
detached embeddings (gathered from all ranks: the batches the bound is taken over, since its
standardisation uses the batch's statistics) and takes club.estimator_steps AdamW steps on them after
every applied step, so that the next step's bound is taken through an estimator fitted to the encoders as
they now are.

`Objective` owns everything of the estimator's optimisation -- the estimator, its AdamW, its learning-rate
schedule and the step's buffer of embeddings -- and checkpoints it as one Stateful part
(`state_dict` / `load_state_dict`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.distributed.checkpoint.state_dict import (
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from core import distributed as dist_utils
from core.config import Config
from model.club import CLUBEstimator
from train import losses
from train.optim import lr_schedule

# club.null_margin: the bound's null distribution from this many shufflings of the batch's pairs, and the quantile
# of it a bound must pass to count (a one-sided permutation test at 5%).
NULL_PERMUTATIONS = 16
NULL_QUANTILE = 0.95
NULL_STREAM = 17  # the permutations' own seed stream, apart from the noise's


def inert_settings(cfg: Config) -> dict[str, str]:
    """The objective's settings that cannot change a run of `cfg`, each with why: with loss.lambda_dis = 0 the
    main model never takes the bound's gradient, so what shapes that term does nothing (the estimator still trains
    and its bound is logged); with both contrastive weights 0 the contrasts' form does nothing. tests/test_objective.py
    trains with each of them changed and finds the same weights."""
    inert = {}
    if cfg.loss.lambda_dis == 0:
        inert.update({f"club.{k}": "loss.lambda_dis is 0" for k in ("hinge", "margin", "null_margin", "main_every")})
    if cfg.loss.lambda_task == 0 and cfg.loss.lambda_emb == 0:
        inert.update({f"loss.{k}": "loss.lambda_task and loss.lambda_emb are 0" for k in ("contrast", "temperature")})
    return inert


# What a batch can leave a loss without: the share of the step's micro-batches that met it, logged under these names;
# train/step.py reads which ones happened with the step's one host sync and the trainer says each the first time.
UNPAIRED = ("batches_of_one_clip", "batches_without_positive_task", "batches_without_negative_task",
            "batches_without_positive_emb", "batches_without_negative_emb")


def unpaired(labels: torch.Tensor, space: str) -> dict[str, torch.Tensor]:
    """1.0 where the gathered batch's labels give its contrastive loss no positive pair (every label once: the loss
    is 0) or no negative (one label: it is constant), else 0.0; on the device, no host sync."""
    same = labels[:, None] == labels[None, :]
    return {f"batches_without_positive_{space}": (same.sum() == labels.numel()).float(),
            f"batches_without_negative_{space}": same.all().float()}


class Objective:
    """The losses of a micro-batch and the estimator's steps after an optimizer step."""

    def __init__(self, cfg: Config, club: CLUBEstimator, *, device: torch.device):
        self.cfg, self.device = cfg, device
        self.club = club.to(device)  # replicated by its builder (train/setup.py training_step)
        c = cfg.club
        self.opt = torch.optim.AdamW(self.club.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        self.sched = lr_schedule(self.opt, warmup_steps=c.warmup_steps, total_steps=cfg.train.max_steps,
                                 schedule="constant")
        self._batches: list[tuple[torch.Tensor, torch.Tensor]] = []  # this step's (z_task, z_emb), detached

    # ------------------------------------------------------------------ the losses
    def noise_and_sigmas(self, latents: torch.Tensor, *, step: int, micro: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample noise and sigma from (seed, step, the sample's index in the step's global batch), the
        index counting micro-batch by micro-batch, rank by rank: one process with batch 4, or 2 micro-batches
        of 2, or 2 ranks of 2, draw the same noise for the same position."""
        lc, b, device = self.cfg.loss, latents.shape[0], latents.device
        noises, sigmas = [], []
        first = (micro * dist_utils.world_size() + dist_utils.rank()) * b
        for i in range(b):
            words = np.random.SeedSequence([self.cfg.train.seed, step, first + i]).generate_state(2)
            g = torch.Generator(device=device).manual_seed(int(words[0]) << 32 | int(words[1]))
            sigmas.append(losses.sample_sigmas(1, shift=lc.sigma_shift, density=lc.sigma_density,
                                               logit_mean=lc.logit_mean, logit_std=lc.logit_std, generator=g,
                                               device=device))
            noises.append(torch.randn((1, *latents.shape[1:]), generator=g, device=device, dtype=latents.dtype))
        return torch.cat(noises), torch.cat(sigmas)

    def applies_disentangle(self, step: int) -> bool:
        return self.cfg.loss.lambda_dis > 0 and step % self.cfg.club.main_every == 0

    def null_margin(self, z_task: torch.Tensor, z_emb: torch.Tensor, *, step: int, micro: int) -> torch.Tensor:
        """club.null_margin: the bound's null at this gathered batch, its NULL_QUANTILE over NULL_PERMUTATIONS
        shufflings of the (z_task, z_emb) pairs (a permutation test: pairs that share nothing but the batch), drawn
        from (seed, step, micro-batch), the same on every rank. No gradient."""
        words = np.random.SeedSequence([self.cfg.train.seed, step, micro, NULL_STREAM]).generate_state(2)
        g = torch.Generator().manual_seed(int(words[0]) << 32 | int(words[1]))
        n = z_emb.shape[0]
        with torch.no_grad():
            nulls = torch.stack([self.club.bound(z_task, z_emb[torch.randperm(n, generator=g).to(z_emb.device)])
                                 for _ in range(NULL_PERMUTATIONS)])
        return torch.quantile(nulls.float(), NULL_QUANTILE)

    def losses(self, out, *, latents: torch.Tensor, noise: torch.Tensor, batch: dict,
               apply_dis: bool, step: int = 0, micro: int = 0) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """(detached losses and counts, the main loss) of one micro-batch from the model's output; keeps the
        gathered, detached embeddings for the estimator's steps."""
        lc, device = self.cfg.loss, self.device
        z_task, z_emb = dist_utils.gather_with_grad(out.z_task), dist_utils.gather_with_grad(out.z_emb)
        self._batches.append((z_task.detach(), z_emb.detach()))
        with torch.no_grad():  # the estimator's loss before this step's update, for the logs
            club_loss = self.club.learning_loss(*self._batches[-1])
        task_labels = dist_utils.gather(batch["task_label"].to(device))
        emb_labels = dist_utils.gather(batch["embodiment_label"].to(device))
        fm = losses.flow_matching_loss(out.pred, losses.flow_matching_target(latents, noise))
        contrast = losses.CONTRASTS[lc.contrast]
        task_c = contrast(z_task, task_labels, temperature=lc.temperature)
        emb_c = contrast(z_emb, emb_labels, temperature=lc.temperature)
        with torch.set_grad_enabled(apply_dis):
            dis = self.club.bound(z_task, z_emb)
        loss = fm + lc.lambda_task * task_c + lc.lambda_emb * emb_c
        if apply_dis:
            # A negative bound means the estimator, frozen for this step, predicts worse than the marginal:
            # its gradient would push z_task to anti-predict z_emb, not to forget it (club.hinge). A bound within
            # its null (club.null_margin; or club.margin) is left alone too: stepping on noise slowed the task down.
            c = self.cfg.club
            term = dis
            if c.hinge:
                margin = self.null_margin(z_task, z_emb, step=step, micro=micro) if c.null_margin else c.margin
                term = (dis - margin).clamp(min=0)
            loss = loss + lc.lambda_dis * term
        parts = dict(loss=loss.detach(), loss_fm=fm.detach(), loss_task_contrast=task_c.detach(),
                     loss_emb_contrast=emb_c.detach(), loss_disentangle=dis.detach(), club_learning_loss=club_loss)
        for space, z, labels in (("task", z_task, task_labels), ("emb", z_emb, emb_labels)):
            # Counts (always finite): summed over micro-batches like the losses (then / accum), ratio unchanged.
            parts[f"top1_{space}_hits"], parts[f"top1_{space}_anchors"] = losses.contrastive_top1(z.detach(), labels)
            parts.update(unpaired(labels, space))
        parts["batches_of_one_clip"] = torch.full((), float(task_labels.numel() < 2), device=device)
        return parts, loss

    # ------------------------------------------------------------------ the estimator's steps
    def begin_step(self) -> None:
        self._batches = []

    def estimator_steps(self, applied: bool) -> None:
        """After an optimizer step: club.estimator_steps AdamW steps of the estimator on the step's embeddings
        (each micro-batch weighted 1 / its count, gradients averaged over the ranks); none when the step was
        skipped. Then the estimator's schedule moves on with the main one."""
        if applied:
            for _ in range(self.cfg.club.estimator_steps):
                self.opt.zero_grad(set_to_none=True)
                for z_task, z_emb in self._batches:
                    (self.club.learning_loss(z_task, z_emb) / len(self._batches)).backward()
                dist_utils.average_gradients(self.club)
                self.opt.step()
            self.sched.step()
        self._batches = []

    @staticmethod
    def log_likelihood(learning_loss: float, embed_dim: int) -> float:
        """The estimator's mean log q(z_emb | z_task) of the true pairs, in nats (its loss drops the constant)."""
        return -learning_loss - embed_dim / 2 * math.log(2 * math.pi)

    # ------------------------------------------------------------------ Stateful
    def state_dict(self) -> dict:
        return dict(estimator=get_model_state_dict(self.club), optim=get_optimizer_state_dict(self.club, self.opt),
                    schedule=self.sched.state_dict())

    def load_state_dict(self, state: dict) -> None:
        set_model_state_dict(self.club, state["estimator"])
        set_optimizer_state_dict(self.club, self.opt, state["optim"])
        self.sched.load_state_dict(state["schedule"])
