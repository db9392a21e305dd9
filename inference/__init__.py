"""Inference with a trained export, on the hardware that is there: edit a clip, translate a shard set.

    import inference
    pipe = inference.load("export/")
    frames = pipe.edit(video=..., mask=..., motion=..., objects=..., prompt=..., embodiment_image=robot)

    python -m inference.translate --export E --shards HUMAN --embodiment-image robot.png --embodiment NAME --out OUT

Imports nothing from the trainer (train/, bench/) nor from evaluation/: the model comes from the model layer,
the export format from checkpoints/, the sample schema from data/.
"""

from inference.pipeline import Pipeline, Settings, load, read_image

__all__ = ["Pipeline", "Settings", "load", "read_image"]
