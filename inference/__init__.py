"""Inference with a trained export, on the hardware that is there: edit a clip, translate a shard set.

    import inference
    pipe = inference.load("export/")
    for clip in inference.read_clips("shards/"):                   # a shard set's clips, as edit takes them
        frames = pipe.edit(**clip.inputs, embodiment_image=robot)   # video, mask, motion, objects, prompt

    python -m inference.translate --export E --shards HUMAN --embodiment-image robot.png --embodiment NAME --out OUT

Imports nothing from the trainer (train/, bench/) nor from evaluation/: the model comes from the model layer,
the export format from checkpoints/, the sample schema from data/.
"""

from data.clips import ShardClip, read_clips
from inference.pipeline import Pipeline, Settings, load, read_image

__all__ = ["Pipeline", "Settings", "ShardClip", "load", "read_clips", "read_image"]
