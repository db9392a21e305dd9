"""Object 6-D trajectories and agent masks from raw video (run by `python -m data.trajectories`).

One module per stage, each a function or a class with one call, arrays in and out:

    detect.py    Grounding DINO: frame uint8 [H, W, 3] + phrase -> boxes (object from the prompt, agents)
    track.py     SAM2 video: video [F, H, W, 3] + boxes on one frame -> bool masks [objects, F, H, W]
    depth.py     Depth Anything: video -> prediction [F, H, W]; alignment, smoothing, metric scale from the wrists
    lift.py      metric depth [H, W] + object mask + K -> points [N, 3] (camera frame, metres)
    icp.py       clouds [F x [N, 3]] -> trimmed ICP, chained (and refined on an object model) -> Trajectory
    agent.py     agent masks -> their union, dilated -> bool [F, H, W]
    pipeline.py  one decoded sample through all of them -> ClipResult (objects [F, 1, 9], mask, statistics)
    run.py       rank split, resumable per-clip results, merge into shards, quality report
    config.py    the settings (TrajectoryConfig), loaded by core/config_io.py
    synthetic.py RGB-D sequences with known rigid motion, for checking lifting and registration
    tiny.py      tiny random-weight twins of the three models, saved in the published layout
"""
