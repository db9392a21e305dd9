"""CLUB variational estimator q(z_emb | z_task) (paper, appendix "CLUB Variational Model Details").

Trained by its own optimizer on detached embeddings (`learning_loss`); the main model minimises
`bound`, whose gradient reaches the encoders but never the estimator (docs/architecture.md, "Objective").

With `standardize` (the default, `club.standardize`) the estimator reads z_task standardised per
dimension over the batch and predicts the L2-normalised z_emb, the direction the embodiment
contrast shapes. Both maps are taken with gradient, so the bound does not change under a positive
affine map of z_task per dimension or a rescaling of z_emb, as the mutual information does not. On
raw embeddings (`standardize=False`, the CLUB reference's form) the bound also falls when z_emb
shrinks, a fall that removes nothing z_task knows of the embodiment.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call



def club_bound(mu: torch.Tensor, logvar: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """All-pairs CLUB upper bound on I(x; y) (Cheng et al. 2020, eq. for I_CLUB).

    With q(y | x_i) = N(mu_i, exp(logvar_i)) and rows [N, D]:
        pos_i = -sum_d (mu_i - y_i)^2 / (2 exp(logvar_i))
        neg_i = -sum_d mean_j (y_j - mu_i)^2 / (2 exp(logvar_i))      (j over all N, i included)
        bound = mean_i (pos_i - neg_i)
    The log-variance and 2*pi terms of log q cancel between pos and neg. The mean over j is taken
    in O(N D) via mean_j (y_j - mu_i)^2 = var(y) + (mean(y) - mu_i)^2 (population variance), an
    exact identity with no [N, N, D] tensor and no E[y^2] - E[y]^2 cancellation.
    """
    mu, logvar, y = mu.float(), logvar.float(), y.float()
    inv_var = torch.exp(-logvar)
    y_mean = y.mean(dim=0, keepdim=True)
    y_var = (y - y_mean).pow(2).mean(dim=0, keepdim=True)
    pos = -((mu - y).pow(2) * inv_var).sum(dim=1) / 2
    neg = -((y_var + (y_mean - mu).pow(2)) * inv_var).sum(dim=1) / 2
    return (pos - neg).mean()


def club_learning_loss(mu: torch.Tensor, logvar: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the true pairs under q(y | x) = N(mu, exp(logvar)).

    mean_i sum_d [(mu - y)^2 / exp(logvar) + logvar] / 2; the constant D/2 * log(2 pi) is dropped
    (it has no gradient). The CLUB reference's `learning_loss` is the same without the 1/2.
    """
    mu, logvar, y = mu.float(), logvar.float(), y.float()
    return (((mu - y).pow(2) * torch.exp(-logvar) + logvar).sum(dim=1) / 2).mean()


def _mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_dim, hidden_dim),
        nn.GELU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.GELU(),
        nn.Linear(hidden_dim, out_dim),
    )


class CLUBEstimator(nn.Module):
    """Gaussian q(y | x) = N(mu(x), exp(logvar(x))) with x = z_task, y = z_emb.

    Two separate heads, each three linear layers with GELU in between (Linear-GELU-Linear-GELU-
    Linear); the log-variance head ends in Tanh, so logvar is in (-1, 1). Separate heads follow
    the CLUB reference (`p_mu`, `p_logvar`) and read the paper's "three linear layers with GELU"
    as the depth of each head. Not part of the main model: it has its own AdamW and is replicated
    (not sharded) across ranks.
    """

    def __init__(self, *, x_dim: int, y_dim: int, hidden_dim: int = 128, standardize: bool = True):
        super().__init__()
        self.standardize = standardize
        self.mu = _mlp(x_dim, hidden_dim, y_dim)
        self.logvar = nn.Sequential(_mlp(x_dim, hidden_dim, y_dim), nn.Tanh())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [N, x_dim] -> (mu, logvar), each [N, y_dim], in the estimator's dtype."""
        x = x.to(self.mu[0].weight.dtype)
        return self.mu(x), self.logvar(x)

    def inputs(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(estimator input, target) from z_task [N, x_dim] and z_emb [N, y_dim] of one batch.

        Standardised: x per dimension by the batch's mean and (population) standard deviation, y to
        unit length, in float32. A dimension constant over the batch maps to 0; a batch of one
        gives an all-zero x, and a zero bound.
        """
        if not self.standardize:
            return x, y
        x, y = x.float(), y.float()
        centred = x - x.mean(dim=0, keepdim=True)
        scale = centred.pow(2).mean(dim=0, keepdim=True).add(1e-12).sqrt()
        return centred / scale, nn.functional.normalize(y, dim=-1)

    def learning_loss(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Negative log-likelihood of the true pairs; trains the estimator only.

        x and y are detached here as well: maximising the likelihood w.r.t. the encoders would
        push them towards more, not less, mutual information. Standardisation uses this batch's
        statistics, so the estimator must learn from the same batches the bound is taken over.
        """
        x, y = self.inputs(x.detach(), y.detach())
        mu, logvar = self(x)
        return club_learning_loss(mu, logvar, y)

    def bound(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """All-pairs CLUB upper bound on I(x; y); gradients reach x and y, never the estimator.

        The forward runs through `functional_call` with detached copies of the parameters, so the
        main model's backward leaves every `.grad` of the estimator untouched (None if never set),
        and the estimator's optimizer only ever sees `learning_loss` gradients.
        """
        x, y = self.inputs(x, y)
        params = {name: p.detach() for name, p in self.named_parameters()}
        mu, logvar = functional_call(self, params, (x,))
        return club_bound(mu, logvar, y)
