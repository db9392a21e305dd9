"""Cross-embodiment transfers (a clip rendered with another embodiment's z_emb) and what they are measured
against: the transfer metrics of evaluation.evaluate, shared with the in-run validation (evaluation/validation.py).

What a transfer is measured against:
- `cut_counterparts`: the counterparts (data.synthetic --counterparts, data/counterparts.py) of held-out clips,
  cut as the stream cut each clip, so that they compare frame for frame with what the model renders.
- `against_counterpart`: a transfer against the counterpart of its target embodiment, over the frame and in the
  agent region (the union of the source's and the counterpart's dilated agent masks: PSNR over its pixels, SSIM
  and LPIPS over its bbox, all frames).
- `measure_swap`: one swap's effect (the pixel change against the clip's own rendering inside and outside its
  agent mask) and its comparison with the counterpart; what evaluation and validation both measure per swap.
- `agent_crop`: an agent image of a clip from an agent mask, the crop data.trajectories stores as a clip's
  embodiment image without a catalogue (data/embodiment_image.py `agent_box` + `box_crop`: the mask's bbox in
  the frame where it is largest, letterboxed); the transfer probe's input.

The evaluation's transfer metrics (evaluation.evaluate's docstring says what each reports; `args` is that
command's arguments, `records` its held-out clips, `render(record, z_emb[, neutral=True])` its sampler, the
inference pipeline's):
- `swap_transfers`: the embodiment-swap effect, background preservation, fidelity against counterparts.
- `transfer_probe`: does the generated agent read as the target embodiment?
- `transfer_fvd`: FVD of the transfers to each target embodiment against its held-out clips.
- `image_transfers`: transfers to a target embodiment image, with background preservation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from core.cli import UserError
from data.counterparts import counterparts_of, cut_like
from data.embodiment_image import agent_box, box_crop
from evaluation import media
from evaluation import metrics as M
from evaluation.lpips import lpips_video

NO_I3D = "no --i3d given (the TorchScript I3D of the standard FVD, a local path)"


def cut_counterparts(shards: str, batches: list[dict], *, num_frames: int, height: int,
                     width: int) -> tuple[dict, str | None]:
    """({key: {embodiment: {"video" uint8 [F, H, W, 3], "mask" bool [F, H, W]}}} for the clips among `batches`
    (batch size 1, as held_out_batches yields them) that have counterparts, cut as each clip was; and None or why
    none could be looked for (data/counterparts.py)."""
    metas = {b["key"][0]: b["meta"][0] for b in batches}
    found, why = counterparts_of(shards, list(metas))
    cut = {}
    for key, by_embodiment in found.items():
        try:
            cut[key] = {embodiment: cut_like(c, metas[key], num_frames=num_frames, height=height, width=width)
                        for embodiment, c in by_embodiment.items()}
        except ValueError as exc:
            raise UserError(f"{shards}: sample {key}: its counterparts cannot be cut as the clip was ({exc})") from None
    return cut, why


def against_counterpart(fake: torch.Tensor, target: dict, source_mask: torch.Tensor, lpips_model=None) -> dict:
    """A transfer (uint8 [F, H, W, 3]) against the counterpart of its target embodiment (a `cut_counterparts`
    entry): psnr, ssim (and lpips with `lpips_model`) over the frame; agent_psnr, agent_ssim, agent_lpips in the
    agent region and its share of the pixels, agent_fraction. None where a value cannot be computed (an empty
    region, a bbox under the 11-pixel SSIM window, frames or a region too small for LPIPS' AlexNet trunk)."""
    real = torch.from_numpy(target["video"])
    region = source_mask.bool() | torch.from_numpy(target["mask"])
    f, r = fake.float() / 255, real.float() / 255
    agent = M.agent_region(f, r, region)
    row = dict(psnr=M.psnr(f, r), ssim=M.ssim(f, r), agent_psnr=agent["psnr"], agent_ssim=agent["ssim"],
               agent_fraction=agent["fraction"], lpips=None, agent_lpips=None)
    if lpips_model is not None:
        try:
            row["lpips"] = lpips_video(lpips_model, fake[None], real[None])
            if agent["box"] is not None:
                y0, y1, x0, x1 = agent["box"]
                row["agent_lpips"] = lpips_video(lpips_model, fake[None, :, y0:y1, x0:x1], real[None, :, y0:y1, x0:x1])
        except ValueError:  # frames or the region too small for the AlexNet trunk: left None
            pass
    return row



def measure_swap(fake: torch.Tensor, own: torch.Tensor, mask: torch.Tensor, counterpart: dict | None = None,
                 lpips_model=None) -> dict:
    """One swap: a transfer `fake` (uint8 [F, H, W, 3]) against the clip's own rendering `own`: inside, outside, the
    mean absolute pixel change (0-255) inside the source's agent mask `mask` (bool [F, H, W]) and outside it (None
    for an empty region); and counterpart, `against_counterpart` of the transfer when the clip has a counterpart of
    the target embodiment (a `cut_counterparts` entry), else None."""
    inside, outside = M.masked_change(fake, own, mask)
    return dict(inside=inside, outside=outside,
                counterpart=None if counterpart is None else against_counterpart(fake, counterpart, mask, lpips_model))

def agent_crop(video: torch.Tensor, mask: torch.Tensor, size: int) -> np.ndarray | None:
    """uint8 [size, size, 3]: the pixels of `video` (uint8 [F, H, W, 3]) in the bbox of `mask` (bool [F, H, W]) in
    the frame where the mask is largest, letterboxed; None when no frame has a mask pixel."""
    found = agent_box(mask.numpy())
    if found is None:
        return None
    frame, box = found
    return box_crop(np.ascontiguousarray(video[frame].numpy()), box, size)


def swap_transfers(args, records, render, generated: list, unavailable: dict, out: Path,
                   lpips_model=None, baseline=None) -> tuple[dict, list[dict]]:
    """The embodiment-swap effect: the first --swap-clips clips rendered again with the z_emb of a clip of another
    embodiment (same seed, same context); the mean absolute pixel change against the clip's own rendering inside
    its agent mask and outside it; background preservation against the source; and, where the clip has a
    counterpart of the target embodiment, the transfer's fidelity against it (`measure_swap`,
    `against_counterpart`). The first --videos of them are written as videos (source | own | swapped
    [| counterpart]). Returns the result and the transfers: {"index" (of the source record), "source", "target"
    (embodiments), "video" uint8 [F, H, W, 3]}.

    With --agent-words neutral the backbone reads the prompt without its agent words (data.prompts) in both
    renderings, so the prompt cannot draw the source's agent whatever z_emb says.

    `baseline(record, image)`, when given, renders each swap again by the VACE baseline (the target clip's
    embodiment image as the reference image), measured as the transfers are (`vace_baseline` in the result; each
    transfer's "baseline_video" is its rendering)."""
    inside, outside, background, fidelity, rendered, transfers = [], [], [], [], [], 0
    vace = {"background": [], "fidelity": []}
    references = {"own": [], "unchanged": []}  # the clip's own rendering and the source itself, against the same
    counterparts, why = cut_counterparts(args.shards, [r["batch"] for r in records[:args.swap_clips]],
                                         num_frames=args.num_frames, height=args.height, width=args.width)
    for i, r in enumerate(records[:args.swap_clips]):
        others = [o for o in records if o["embodiment"] != r["embodiment"]]
        if not others:
            continue
        other = others[i % len(others)]
        own = generated[i]
        if args.agent_words == "neutral":
            own = render(r, r["z_emb"], neutral=True)
            fake = render(r, other["z_emb"], neutral=True)
        else:
            fake = render(r, other["z_emb"])
        rendered.append(dict(index=i, source=r["embodiment"], target=other["embodiment"], video=fake))
        source, mask = r["batch"]["video"][0], r["batch"]["mask"][0]
        target = counterparts.get(r["key"], {}).get(other["embodiment"])
        swap = measure_swap(fake, own, mask, target, lpips_model)
        if swap["inside"] is not None and swap["outside"] is not None:
            inside.append(swap["inside"])
            outside.append(swap["outside"])
        background.append(M.background_preservation(fake.float() / 255, source.float() / 255, mask, dilate=args.dilate))
        if baseline is not None:
            edited = baseline(r, np.ascontiguousarray(other["batch"]["embodiment_image"][0].numpy()))
            rendered[-1]["baseline_video"] = edited
            vace["background"].append(M.background_preservation(edited.float() / 255, source.float() / 255, mask,
                                                                 dilate=args.dilate))
            if target is not None:
                vace["fidelity"].append(dict(against_counterpart(edited, target, mask, lpips_model),
                                             target=other["embodiment"]))
        panels = [source.numpy(), own.numpy(), fake.numpy()]
        if target is not None:
            fidelity.append(dict(swap["counterpart"], target=other["embodiment"]))
            references["own"].append(against_counterpart(own, target, mask))
            references["unchanged"].append(against_counterpart(source, target, mask))
            panels.append(target["video"])
        if transfers < args.videos:
            media.write_video(out / "videos" / f"transfer-{i:03d}-to-{other['embodiment']}.mp4", panels, args.fps)
            transfers += 1
    if not inside:
        unavailable["cross_embodiment"] = ("--swap-clips 0" if args.swap_clips <= 0 else
                                           "the held-out clips have a single embodiment")
        return dict(videos=transfers), rendered
    result = dict(videos=transfers, clips=len(inside), agent_words=args.agent_words,
                  swap_change_inside_mask=sum(inside) / len(inside),
                  swap_change_outside_mask=sum(outside) / len(outside),
                  background=dict(dilate_px=args.dilate, psnr=_mean(background, "psnr"),
                                  ssim=_mean(background, "ssim"), fraction=_mean(background, "background_fraction")))
    if baseline is not None:
        result["vace_baseline"] = _vace_baseline(vace, args.dilate)
    if fidelity:
        result["counterpart"] = dict(
            clips=len(fidelity),
            region="union of the source's and the counterpart's dilated agent masks: PSNR over its pixels, "
                   "SSIM and LPIPS over its bbox (all frames)",
            **{name: _mean(fidelity, name) for name in ("psnr", "ssim", "lpips", "agent_psnr", "agent_ssim",
                                                        "agent_lpips", "agent_fraction")},
            references={"about": "the same measures of the clip's own rendering (own z_emb: what the swap starts from) "
                                 "and of the source clip itself (an edit that changes nothing) against the counterpart",
                        **{name: {k: _mean(rows, k) for k in ("psnr", "ssim", "agent_psnr", "agent_ssim")}
                           for name, rows in references.items()}},
            # per target embodiment: transfers to one the backbone never drew are read apart (bench.ablations)
            by_target={t: dict(clips=len(rows), **{k: _mean(rows, k) for k in ("psnr", "agent_psnr", "agent_ssim",
                                                                               "agent_lpips")})
                       for t in sorted({f["target"] for f in fidelity})
                       for rows in [[f for f in fidelity if f["target"] == t]]})
    else:
        unavailable["transfer_vs_counterpart"] = why or (
            "no transferred clip has a counterpart of its target embodiment (data.synthetic --counterparts)")
    return result, rendered


def _vace_baseline(rows: dict, dilate: int) -> dict:
    fidelity = rows["fidelity"]
    return dict(
        about="the backbone alone (its own VACE branch, no trained part), the target clip's embodiment image as VACE's "
              "reference image, on the same swaps, seeds and counterparts as the transfers",
        clips=len(rows["background"]),
        background=dict(dilate_px=dilate, psnr=_mean(rows["background"], "psnr"),
                        ssim=_mean(rows["background"], "ssim")),
        counterpart=None if not fidelity else dict(
            clips=len(fidelity),
            **{name: _mean(fidelity, name)
               for name in ("psnr", "ssim", "lpips", "agent_psnr", "agent_ssim", "agent_lpips")},
            by_target={t: dict(clips=len(group), **{k: _mean(group, k) for k in ("psnr", "agent_psnr", "agent_ssim",
                                                                                "agent_lpips")})
                       for t in sorted({f["target"] for f in fidelity})
                       for group in [[f for f in fidelity if f["target"] == t]]}))


def _mean(rows: list[dict], name: str) -> float | None:
    values = [row[name] for row in rows if row.get(name) is not None]
    return sum(values) / len(values) if values else None


def _crop_embeddings(model, frozen, crops: list[np.ndarray]) -> torch.Tensor:
    """z_emb [N, D] of agent crops (uint8 [s, s, 3]): the export's frozen image encoder, then the embodiment
    encoder, as for an embodiment image."""
    rows = []
    with torch.no_grad():
        for k in range(0, len(crops), 16):
            features = frozen.encode_image(torch.from_numpy(np.stack(crops[k:k + 16])))
            rows.append(model.embodiment_encoder(features.float()).float().cpu())
    return torch.cat(rows)


def transfer_probe(args, records, generated: list, transfers: list[dict], model, frozen,
                    unavailable: dict) -> dict | None:
    """Does the generated agent read as the target embodiment? Each clip's agent crop (`agent_crop`, the crop
    data.trajectories stores: the source clip's agent mask, which the transfer keeps) of the source, of its
    reconstruction and of its transfers, each encoded to z_emb; a linear embodiment probe fit on the
    source crops (k-fold, --probe-folds) classifies every reconstruction and transfer with the fold's probe that
    never saw its source clip (whose scene the transfer keeps), the folds stratified by embodiment (else that
    probe leans against the source's embodiment: linear_probe). None, with the reason in `unavailable`, when it
    cannot be computed."""
    if not transfers:
        unavailable["transfer_probe"] = f"no transfers ({unavailable.get('cross_embodiment', 'none rendered')})"
        return None
    crops, origin = [], {}  # source crops; origin: record index -> row
    size = int(records[0]["batch"]["embodiment_image"].shape[1])  # one size for all: they are encoded together
    for j, r in enumerate(records):
        crop = agent_crop(r["batch"]["video"][0], r["batch"]["mask"][0], size)
        if crop is not None:
            origin[j] = len(crops)
            crops.append(crop)
    embodiments = [records[j]["embodiment"] for j in origin]
    if len(crops) < 6 or len(set(embodiments)) < 2:
        unavailable["transfer_probe"] = (
            f"{len(crops)} held-out clips with agent pixels in their mask (of {len(records)}), of "
            f"{len(set(embodiments))} embodiment(s): the probe needs 6 clips or more of two embodiments or more")
        return None
    classes = sorted(set(embodiments))
    own = [(j, records[j]["embodiment"]) for j in origin]  # the reconstructions
    moved = [t for t in transfers if t["index"] in origin and t["target"] in classes]
    if not moved:
        unavailable["transfer_probe"] = "no transfer's source clip has agent pixels in its mask"
        return None
    extra = [agent_crop(generated[j], records[j]["batch"]["mask"][0], size) for j, _ in own]
    extra += [agent_crop(t["video"], records[t["index"]]["batch"]["mask"][0], size) for t in moved]
    rows = [origin[j] for j, _ in own] + [origin[t["index"]] for t in moved]
    z = _crop_embeddings(model, frozen, crops + extra)
    probe = M.linear_probe(z[:len(crops)], embodiments, folds=min(args.probe_folds, len(crops)), seed=args.seed,
                           apply_to=(z[len(crops):], rows), stratified=True)
    predicted = probe["applied"]
    recon, moved_pred = predicted[:len(own)], predicted[len(own):]
    return dict(
        crop=("data/embodiment_image.py agent_box + box_crop of the source clip's agent mask (the mask's bbox in "
              "the frame where it is largest, letterboxed to the first clip's embodiment image size), as "
              "data.trajectories derives a clip's agent crop"),
        probe=("linear (evaluation/metrics.py linear_probe), stratified k-fold over the source crops: each "
               "reconstruction and transfer classified by the probe of the fold that held its source clip out"),
        embodiments=classes, chance=1 / len(classes), chance_rule="1 / number of embodiments",
        clips=len(crops), folds=probe["folds"], transfers=len(moved),
        left_out=len(transfers) - len(moved),
        target_accuracy=sum(p == t["target"] for p, t in zip(moved_pred, moved)) / len(moved),
        target_accuracy_by_target={c: (sum(p == c for p, t in pairs) / len(pairs))
                                   for c in classes
                                   for pairs in [[(p, t) for p, t in zip(moved_pred, moved) if t["target"] == c]]
                                   if pairs},
        source_rate=sum(p == t["source"] for p, t in zip(moved_pred, moved)) / len(moved),
        source_crop_accuracy=probe["accuracy"],
        reconstruction_accuracy=sum(p == e for p, (_, e) in zip(recon, own)) / len(own))


def transfer_fvd(args, records, transfers: list[dict], i3d, real_features, unavailable: dict) -> dict | None:
    """FVD of the transfers to each target embodiment against the held-out real clips of that embodiment, for the
    embodiments with --fvd-min-clips of each or more; per embodiment and the mean weighted by their transfers. None,
    with the reason in `unavailable`, when no embodiment has enough."""
    if i3d is None:
        unavailable["transfer_fvd"] = NO_I3D
        return None
    if not transfers:
        unavailable["transfer_fvd"] = f"no transfers ({unavailable.get('cross_embodiment', 'none rendered')})"
        return None
    rows, short = {}, []
    for embodiment in sorted({t["target"] for t in transfers}):
        fakes = [t["video"] for t in transfers if t["target"] == embodiment]
        real = [j for j, r in enumerate(records) if r["embodiment"] == embodiment]
        if min(len(fakes), len(real)) < args.fvd_min_clips:
            short.append(f"{embodiment}: {len(fakes)} transfers, {len(real)} held-out clips")
            continue
        rows[embodiment] = dict(transfers=len(fakes), real_clips=len(real),
                                fvd=M.frechet_distance_of_features(real_features[real], i3d(torch.stack(fakes))))
    if not rows:
        unavailable["transfer_fvd"] = (f"fewer than --fvd-min-clips {args.fvd_min_clips} transfers or held-out clips "
                                       f"of every target embodiment ({'; '.join(short)}; more: --swap-clips, "
                                       f"--max-clips)")
        return None
    total = sum(row["transfers"] for row in rows.values())
    return dict(min_clips=args.fvd_min_clips, transfers=total,
                fvd=sum(row["fvd"] * row["transfers"] for row in rows.values()) / total, per_embodiment=rows,
                left_out=short)


def image_transfers(args, records, render, model, frozen, image, out: Path) -> dict:
    """The first --swap-clips clips rendered with z_emb of the target image (uint8 [h, w, 3]); background
    preservation against the source (PSNR, SSIM outside the dilated agent mask), averaged over the clips."""
    with torch.no_grad():
        z_emb = model.embodiment_encoder(frozen.encode_image(torch.from_numpy(image)[None]).float())
    rows = []
    for i, r in enumerate(records[:args.swap_clips]):
        fake = render(r, z_emb)
        source = r["batch"]["video"][0]
        rows.append(M.background_preservation(fake.float() / 255, source.float() / 255, r["batch"]["mask"][0],
                                              dilate=args.dilate))
        if i < args.videos:
            media.write_video(out / "videos" / f"image-transfer-{i:03d}.mp4", [source.numpy(), fake.numpy()], args.fps)
    return dict(image=str(args.embodiment_image), clips=len(rows), dilate_px=args.dilate,
                background_psnr=_mean(rows, "psnr"), background_ssim=_mean(rows, "ssim"),
                background_fraction=_mean(rows, "background_fraction"))
