"""Real episodes (PH2D, EgoDex) -> shards in the sample schema (docs/architecture.md, The sample and the VACE context).

    python -m data.ingest ph2d   --input DIR --out DIR [options]
    python -m data.ingest egodex --input DIR --out DIR [options]

Both sources are 30 Hz. Episodes are resampled to 15 fps (every `--stride`-th source frame; the
source indices go into meta.frame_indices), cut into non-overlapping clips of `--frames` frames,
and the tail shorter than a clip is dropped and counted. Each clip is one sample, written through
`data.schema.encode_sample` into `shard-%06d.tar` files of about `--shard-size-mb` MiB, with a
manifest.json next to them.

What the sources give and what they lack (recorded per sample in meta["missing"] and
meta["derived"], and summed up in the manifest):

- PH2D (`<task-dir>/processed_episode_<n>.hdf5`): JPEG frames, wrist poses as stored (position +
  6-D rotation, first two rows; in PH2D's head frame), 6 keypoints per hand. No intrinsics, no
  agent mask (written as all ones, VACE's "no mask means all ones"), no objects.
- EgoDex (`<task>/<k>.hdf5` + `<k>.mp4`): world-frame SE(3) transforms of the camera and the hand
  joints, intrinsics. Wrist poses are moved into the camera frame (OpenCV axes, as in
  data/synthetic/world.py), the agent mask is derived by projecting the hand joints. No objects.
- Grip, for both: derived from the thumb-index fingertip distance (`episode.grip_from_distance`).
- Objects, for both: an empty [F, 0, 9] array until the trajectory pipeline exists.

A bad episode (unreadable HDF5, missing dataset, images and states of different lengths,
undecodable frame) is skipped with a one-line warning and counted; the run goes on.
Exit status: 0 when clips were written, 1 when none were, 2 for bad usage (missing input
directory, nothing to ingest, an --out folder holding files ingest did not write: core/outputs.py; an earlier
ingest's output there is replaced, and the command says so).

Modules: episode.py (what the sources share: options, an episode's result, clip planning, frames,
grip, one clip -> one sample), ph2d.py and egodex.py (one source each), run.py (the run over an
input directory, the manifest and summary, the command line; __main__.py runs it).
"""
