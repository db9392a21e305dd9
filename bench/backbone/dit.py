"""The backbone's transformer stage: `WanVACETransformer3DModel` with Wan's flow matching on VACE inputs.

`contexts`: the transformer's training inputs, encoded once by the trained VAE through the same
FrozenModels.vace_context as the method's training: per clip its target latents and `contexts` VACE contexts
(the clip with a mask greyed out, the mask itself): the agent's dilated mask, the box it sweeps over the clip
(data/masks.py `box`: a coarse mask that hides the agent's shape), or a random box (inpainting).
`dit`: flow matching (train/losses.py: x = (1 - s) x0 + s noise, timestep 1000 s, target noise - x0, sigmas
shifted by `shift`) on those inputs and the prompt's features, the prompt dropped to "" for `drop_prompt` of the
samples (so that classifier-free guidance has an unconditional branch). One embodiment (`held_out_embodiment`) is
never a training clip of the transformer, as the pretrained VACE has never seen the target robot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from diffusers import WanVACETransformer3DModel

from bench.backbone.clips import Data, generator, pixels
from bench.backbone.stage import Stage
from core.atomic import atomic_file
from data.masks import coarse_mask, random_box_mask
from model.frozen import FrozenModels, conditioning_video
from train import losses

# The settings the transformer's stage consumes besides the VAE's (its key; bench/backbone/__main__.py).
SETTINGS = ("held_out_embodiment", "contexts", "dit_steps", "dit_batch", "dit_lr", "shift", "drop_prompt")
CONTEXT_KINDS = ("agent", "box", "random")


def transformer_clips(data: Data, held_out_embodiment: str) -> Data:
    """The clips the transformer trains on: every one but the held-out embodiment's."""
    return data.subset([i for i, e in enumerate(data.embodiments) if e != held_out_embodiment])


def context_masks(data: Data, *, contexts: int, seed: int) -> np.ndarray:
    """bool [N, contexts, F, H, W]: each clip's masks to grey out, kinds drawn per clip from CONTEXT_KINDS (the
    agent's mask or its box first, then random boxes)."""
    rng = np.random.default_rng([seed, 7])
    out = np.zeros((len(data.video), contexts, *data.mask.shape[1:]), dtype=bool)
    for i, mask in enumerate(data.mask):
        for k in range(contexts):
            kind = ("agent", "box")[int(rng.integers(2))] if k == 0 else CONTEXT_KINDS[int(rng.integers(3))]
            out[i, k] = (mask if kind == "agent" else coarse_mask(mask, "box") if kind == "box"
                         else random_box_mask(mask.shape, rng))
    return out


@torch.no_grad()
def encode_contexts(frozen: FrozenModels, data: Data, masks: np.ndarray,
                    batch: int = 16) -> tuple[torch.Tensor, torch.Tensor]:
    """(target latents [N, 16, T', h, w], VACE contexts [N, contexts, 96, T', h, w]) through FrozenModels, as the
    method's training builds them."""
    targets, contexts = [], []
    for i in range(0, len(data.video), batch):
        video = pixels(data.video[i:i + batch])
        targets.append(frozen.encode_video(video))
        per = []
        for k in range(masks.shape[1]):
            mask = torch.from_numpy(masks[i:i + batch, k]).float().unsqueeze(1)
            per.append(frozen.vace_context(conditioning_video(video, mask), mask))
        contexts.append(torch.stack(per, 1))
    return torch.cat(targets), torch.cat(contexts)


def dit_loss(model: WanVACETransformer3DModel, *, targets, contexts, text, step: int, seed: int, batch: int,
             shift: float) -> torch.Tensor:
    g = generator(seed, "dit", step)
    n, k = contexts.shape[:2]
    idx = torch.randint(n, (batch,), generator=g)
    which = torch.randint(k, (batch,), generator=g)
    x0, context = targets[idx], contexts[idx, which]
    noise = torch.randn(x0.shape, generator=g)
    sigmas = losses.sample_sigmas(batch, shift=shift, generator=g)
    pred = model(hidden_states=losses.add_noise(x0, noise, sigmas), timestep=sigmas * 1000,
                 encoder_hidden_states=text[idx], control_hidden_states=context,
                 control_hidden_states_scale=torch.ones(len(model.config.vace_layers)), return_dict=False)[0]
    return losses.flow_matching_loss(pred, losses.flow_matching_target(x0, noise))


def train_transformer(s: dict, data: Data, frozen: FrozenModels, *, config: dict, key: str, work: Path,
                      save_every: int, progress: bool = True) -> tuple[WanVACETransformer3DModel, list[float]]:
    """The transformer of `config` (WanVACETransformer3DModel's arguments) trained on `data`'s clips but the
    held-out embodiment's, their contexts encoded by `frozen` (cached in work/ under `key`); resumable."""
    seen = transformer_clips(data, s["held_out_embodiment"])
    cached = work / "contexts.pt"
    targets = contexts = None
    if cached.is_file():
        saved = torch.load(cached, weights_only=True)
        if saved.get("key") == key:
            targets, contexts = saved["targets"], saved["contexts"]
    if targets is None:
        print(f"bench.backbone: encoding {len(seen.video)} clips x {s['contexts']} VACE contexts", flush=True)
        targets, contexts = encode_contexts(frozen, seen, context_masks(seen, contexts=s["contexts"], seed=s["seed"]))
        with atomic_file(cached) as tmp:
            torch.save(dict(key=key, targets=targets, contexts=contexts), tmp)
    rng = np.random.default_rng([s["seed"], 11])
    prompts = ["" if rng.random() < s["drop_prompt"] else p for p in seen.prompts]
    text = torch.cat([frozen.encode_text(prompts[i:i + 64])[0] for i in range(0, len(prompts), 64)])
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(s["seed"] + 1)
        transformer = WanVACETransformer3DModel(**config)
    history = Stage("dit", transformer, steps=s["dit_steps"], lr=s["dit_lr"], key=f"{key}/dit", work=work,
                    save_every=save_every).run(
        lambda step: dit_loss(transformer, targets=targets, contexts=contexts, text=text, step=step, seed=s["seed"],
                              batch=s["dit_batch"], shift=s["shift"]), progress=progress)
    return transformer.eval(), history
