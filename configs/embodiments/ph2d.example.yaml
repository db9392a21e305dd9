# Embodiment image catalogue for PH2D (data/embodiment_image.py), given to data.ingest and data.trajectories:
#
#   python -m data.ingest ph2d --input /data/PH2D --out /data/ph2d --catalogue configs/embodiments/ph2d.yaml
#   python -m data.trajectories --input /data/ph2d --out /data/ph2d-traj --config configs/trajectories.yaml \
#       --catalogue configs/embodiments/ph2d.yaml
#
# Every clip of a catalogued embodiment stores its image as embodiment.png (the paper's "static end-effector
# image C"); with several images one is chosen per clip from its key (reproducible). Without an entry a clip
# gets a crop around its agent (after data.trajectories: the tracked agent), the first frame only as a last
# resort (counted and warned). Paths are relative to this file.
#
# To build it: copy this file to ph2d.yaml next to an images/ folder; list the embodiments that occur
# (`python -m data.inspect /data/ph2d` after a first ingest prints them per embodiment, from each episode's
# `embodiment` attribute: e.g. human_zed, h1_inspire); for each, save ONE image of the end effector alone
# (the human hand, the robot's hand), on a plain background if possible, e.g. a crop of a frame where it is
# unoccluded; say in `provenance` where it came from. Then set `required: true` so that an embodiment
# without an image stops the run (exit 2) instead of falling back.
#
# PLACEHOLDERS: the files below do not ship with the package; ingest refuses this catalogue until they exist.
required: false
embodiments:
  human_zed:
    - file: images/human_zed.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. crop of pick_cup/processed_episode_0.hdf5 left eye, frame 40"
  h1_inspire:
    - file: images/h1_inspire.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. crop of a H1 episode's left eye, frame 0, the Inspire hand open"
