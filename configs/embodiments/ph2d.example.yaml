# Embodiment image catalogue for PH2D (data/embodiment_image.py), given to data.prepare (or data.ingest and
# data.trajectories) with --catalogue:
#
#   python -m data.prepare ph2d --raw /data/PH2D --out /data/ph2d-prepared --catalogue configs/embodiments/ph2d.yaml ...
#
# Every clip of a catalogued embodiment stores one of its images as embodiment.png (the paper's "static
# end-effector image C"), chosen from the clip's key (reproducible). Several images per embodiment: the paper's
# positives for L_emb_contrast are different images of the same agent; with one, z_emb is constant per embodiment
# and the trainer refuses the set (data.allow_departures=[one_embodiment_image] to train anyway). Without an entry a
# clip gets a crop around its tracked agent. Paths are relative to this file.
#
# To build one: take a few photos of each end effector (the human hand, each robot's hand or gripper; open,
# closed, from the side), on a plain background if possible, or crop unoccluded frames of the episodes; put them in
# photos/<embodiment>/ (the names are the episodes' `embodiment` attributes: `python -m data.inspect` on a first
# ingest lists them, e.g. human_zed, h1_inspire), then
#
#   python -m data.catalogue --photos photos --out configs/embodiments/ph2d.yaml --min-images 3 --required
#
# which checks that every photo decodes and each embodiment has at least 3, and writes this format. Edit each
# provenance line to say where the photo came from. `required: true`: an embodiment without an entry stops the
# run (exit 2) instead of falling back; `min_images`: each embodiment needs at least this many images.
#
# PLACEHOLDERS: the files below do not ship with the package; ingest refuses this catalogue until they exist.
required: true
min_images: 3
embodiments:
  human_zed:
    - file: images/human_zed/open.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. crop of pick_cup/processed_episode_0.hdf5 left eye, frame 40, hand open"
    - file: images/human_zed/closed.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. crop of pick_cup/processed_episode_0.hdf5 left eye, frame 80, grasping"
    - file: images/human_zed/side.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. photo of a hand from the side, lab camera"
  h1_inspire:
    - file: images/h1_inspire/open.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. photo of the Unitree H1's Inspire hand, open, plain background"
    - file: images/h1_inspire/closed.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. the same hand closed"
    - file: images/h1_inspire/side.png  # PLACEHOLDER
      provenance: "PLACEHOLDER: e.g. crop of a H1 episode's left eye, frame 0"
