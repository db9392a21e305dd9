"""The clip shape the backbone takes, a property of the Wan2.1 VAE and the transformer's patching: frames 4k+1
(the VAE compresses time by 4 and keeps the first frame on its own), height and width multiples of 16 (the VAE
compresses space by 8, the patch takes 2x2 latent pixels).

Written once, in core/ since the run config (core/config.py) needs it too; the commands that take a shape
(evaluation.evaluate, model.flops, bench.train) and the inference pipeline (with its model's own strides) check
it with `shape_problem`, one message format for all; the FLOP model and the benchmarks size latents with
`latent_shape`.
"""

from __future__ import annotations

TIME_STRIDE = 4  # frames per latent frame after the first (the Wan VAE)
VAE_STRIDE = 8  # pixels per latent pixel along a side (the Wan VAE)
PATCH = 2  # latent pixels per token along a side (the transformer's patch, 1x2x2)


def shape_problem(frames: int, height: int, width: int, *, names: tuple[str, str, str] = ("frames", "height", "width"),
                  time_stride: int = TIME_STRIDE, vae_stride: int = VAE_STRIDE, patch: int = PATCH) -> str | None:
    """None for a clip shape the backbone takes; else one line naming the first value it does not take, by its
    name in `names` (a config key, a command's option), e.g. `data.num_frames: 16 is not 4k+1 (the VAE compresses
    time by 4)` or `--height: 40 is not a multiple of 16 (VAE 8x, patch 2x)`."""
    if (frames - 1) % time_stride:
        return f"{names[0]}: {frames} is not {time_stride}k+1 (the VAE compresses time by {time_stride})"
    for name, value in zip(names[1:], (height, width)):
        if value % (vae_stride * patch):
            return f"{name}: {value} is not a multiple of {vae_stride * patch} (VAE {vae_stride}x, patch {patch}x)"
    return None


def latent_shape(frames: int, height: int, width: int) -> tuple[int, int, int]:
    """(frames, height, width) of the VAE latents of a clip of a shape the backbone takes."""
    return (frames - 1) // TIME_STRIDE + 1, height // VAE_STRIDE, width // VAE_STRIDE
