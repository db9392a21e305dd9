"""The synthetic benchmark world: `world` draws a clip (tasks x embodiments, trajectories, counterparts), `shards`
writes clips as training shards, `python -m data.synthetic` is the command. Kept import-free, so that what reads
the world alone (the benchmark backbone's pretraining) depends on the drawing code alone."""
