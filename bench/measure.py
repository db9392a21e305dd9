"""A cell's evaluation half: its export evaluated on the held-out clips (evaluation.evaluate), read into the
table's cells."""

from __future__ import annotations

import contextlib
import io

from evaluation.evaluate import EvalSettings, evaluate

PROBES = ("task_from_z_task", "embodiment_from_z_task", "embodiment_from_z_emb", "task_from_z_emb",
          "embodiment_from_mask")
def cells_of(metrics: dict, novel: str | None = None) -> dict[str, float | None]:
    """One table row's values from an evaluation's metrics (None where it has none); `novel`: the embodiment the
    backbone never drew, whose transfers get their own cells."""
    probes, rec = metrics["disentanglement"]["probes"], metrics["reconstruction"]
    swap = metrics["cross_embodiment"]
    counterpart = swap.get("counterpart", {})
    own = counterpart.get("references", {}).get("own", {})
    novel_cells = counterpart.get("by_target", {}).get(novel, {})
    cells = {name: probes[name]["accuracy"] if name in probes else None for name in PROBES}
    cells.update(cross_correlation=metrics["disentanglement"]["mean_abs_cross_correlation"],
                 club_bound=metrics["disentanglement"]["club_bound"], psnr=rec["psnr"], ssim=rec["ssim"],
                 lpips=rec.get("lpips"), cond_ratio=metrics["conditioning"]["cond_ratio"],
                 swap_in=swap.get("swap_change_inside_mask"), swap_out=swap.get("swap_change_outside_mask"),
                 background_psnr=swap.get("background", {}).get("psnr"),
                 transfer_agent_psnr=counterpart.get("agent_psnr"), transfer_agent_ssim=counterpart.get("agent_ssim"),
                 transfer_agent_lpips=counterpart.get("agent_lpips"),
                 own_agent_psnr=own.get("agent_psnr"), transfer_psnr=counterpart.get("psnr"),
                 transfer_probe=swap.get("transfer_probe", {}).get("target_accuracy"),
                 **{f"novel_agent_{m}": novel_cells.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")},
                 novel_probe=swap.get("transfer_probe", {}).get("target_accuracy_by_target", {}).get(novel),
                 **_judged(swap.get("judge"), novel))
    return cells


def _judged(judge: dict | None, novel: str | None) -> dict:
    judge = judge or {}
    return dict(judge=judge.get("target_share"), novel_judge=judge.get("target_share_by_target", {}).get(novel),
                judge_renders=judge.get("held_out_accuracy"))


def baseline_cells_of(metrics: dict, novel: str | None = None) -> dict[str, float | None]:
    """The VACE baseline's row: its transfers' cells (evaluate --vace-baseline), every other cell None."""
    vace = metrics["cross_embodiment"]["vace_baseline"]
    fidelity = vace.get("counterpart") or {}
    by_target = fidelity.get("by_target", {}).get(novel, {})
    cells = dict.fromkeys(cells_of(metrics, novel))
    cells.update(background_psnr=vace["background"]["psnr"], transfer_psnr=fidelity.get("psnr"),
                 **{f"transfer_agent_{m}": fidelity.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")},
                 **{f"novel_agent_{m}": by_target.get(f"agent_{m}") for m in ("psnr", "ssim", "lpips")},
                 **_judged(vace.get("judge"), novel))
    return cells


def measure(settings: EvalSettings, *, novel: str | None, quiet: bool = False,
            features: dict | None = None) -> dict[str, float | None]:
    """Evaluate (evaluation.evaluate; `features`: its cache of the held-out clips' frozen features, shared by the
    evaluations of one process) and read the cells: the baseline's when `settings.vace_baseline`."""
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        metrics = evaluate(settings, features=features)
    return baseline_cells_of(metrics, novel) if settings.vace_baseline else cells_of(metrics, novel)
