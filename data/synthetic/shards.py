"""The synthetic world written as training shards: `write_dataset` (data/synthetic/world.py draws the clips).

Each clip becomes one sample of the shard format (data/schema.py), its meta stamped with its provenance; with
counterparts, each clip also carries its render with every other embodiment's look. The same arguments give
byte-identical tars; manifest.json records the arguments, the tasks, the embodiments and the counts.
"""

from __future__ import annotations

from core.config_io import config_hash
from core.outputs import claim
from data.provenance import stamp
from data.schema import encode_counterparts, encode_image, encode_sample
from data.shards import ShardSetWriter, write_manifest
from data.synthetic.world import (AGENT_PROMPTS, GENERIC_PROMPTS, PROMPT_MODES, TASKS, clip_assignment, embodiment_set,
                                  intrinsics, render_clip)


def write_dataset(
    *, out: str, num_clips: int, seed: int, frames: int = 17, height: int = 64, width: int = 64,
    fps: float = 15.0, image_size: int = 64, clips_per_shard: int = 16, prompts: str = "named",
    embodiments: tuple[str, ...] | None = None, counterparts: bool = False,
) -> dict:
    """Write the shards and manifest.json into `out` (claimed first, core/outputs.py: a folder holding other
    files is refused, an earlier call's output is replaced); returns the manifest. `embodiments`: a subset of
    EMBODIMENT_NAMES (None: all); `counterparts`: each clip also drawn with every other one's look."""
    if num_clips < 1 or clips_per_shard < 1 or frames < 1:
        raise ValueError("num_clips, clips_per_shard and frames must be positive")
    if height % 2 or width % 2:
        raise ValueError(f"mp4 needs even frame sizes, got {height}x{width}")
    if prompts not in PROMPT_MODES:
        raise ValueError(f"prompts must be one of {PROMPT_MODES}, got {prompts!r}")
    chosen = embodiment_set(embodiments)
    if counterparts and len(chosen) < 2:
        raise ValueError(f"counterparts need at least two embodiments, got {len(chosen)} "
                         f"({', '.join(e.name for e in chosen)})")
    args = {"num_clips": num_clips, "seed": seed, "frames": frames, "height": height, "width": width,
            "fps": fps, "image_size": image_size, "clips_per_shard": clips_per_shard, "prompts": prompts,
            "embodiments": [e.name for e in chosen], "counterparts": bool(counterparts)}
    output = claim(out, writer="data.synthetic", identity=config_hash(args))
    counts = {"per_task": {}, "per_embodiment": {}, "per_pair": {}}
    with ShardSetWriter(out, max_count=clips_per_shard) as shards:
        for index in range(num_clips):
            _, emb = clip_assignment(index, chosen)
            others = tuple(e.name for e in chosen if e is not emb) if counterparts else ()
            clip = render_clip(index=index, seed=seed, frames=frames, height=height, width=width, fps=fps,
                               image_size=image_size, prompts=prompts, embodiments=chosen, counterparts=others)
            sample = encode_sample(key=clip.key, video=clip.video, mask=clip.mask, motion=clip.motion,
                                   objects=clip.objects, embodiment_image=clip.embodiment_image,
                                   meta=stamp(clip.meta, "data.synthetic", mask_source="synthetic", mask=clip.mask,
                                              objects_source="synthetic",
                                              image_png=encode_image(clip.embodiment_image)))
            sample.update(encode_counterparts({name: (v, m) for name, (v, m, _) in clip.counterparts.items()},
                                              fps=fps))
            shards.write(sample)
            task, emb = clip.meta["task"], clip.meta["embodiment"]
            for group, name in (("per_task", task), ("per_embodiment", emb), ("per_pair", f"{task}/{emb}")):
                counts[group][name] = counts[group].get(name, 0) + 1
    manifest = {
        "source": "synthetic",
        "tasks": [{"name": t.name, "prompt": t.prompt, "colour": list(t.colour), "shape": t.shape} for t in TASKS],
        "prompts": {"named": "named", "generic": list(GENERIC_PROMPTS), "agent": list(AGENT_PROMPTS)}[prompts],
        "embodiments": [e.name for e in chosen],
        "counterparts": bool(counterparts),
        "counts": {"clips": num_clips, "shards": len(shards.names), **counts},
        "shards": shards.names,
        "intrinsics": intrinsics(height=height, width=width).tolist(),
        "args": args,
    }
    write_manifest(out, manifest)
    output.done()
    return manifest
