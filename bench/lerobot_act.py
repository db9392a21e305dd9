"""The paper's downstream step on an exported set: LeRobot loads it and trains ACT on it (a few steps, CPU).

    .venv-lerobot/bin/python bench/lerobot_act.py ROOT [--repo-id local/NAME] [--steps 5] [--batch-size 4]

ROOT is a LeRobot dataset written by `python -m inference.lerobot`. This script imports LeRobot only (not this
package: it runs in LeRobot's own environment, `make lerobot-env`, since LeRobot pins a torch that is not this
package's) and checks what a policy-learning user relies on, through LeRobot's own classes:

1. `LeRobotDatasetMetadata` / `LeRobotDataset(repo_id, root=ROOT)`: episodes, frames, fps, robot type, tasks; every
   frame's item (state and action shapes as info.json declares them, the video frame decoded at its timestamp,
   the task); every episode's video decoded whole (its frame count is the episode's length).
2. ACT: LeRobot's own training command, `lerobot-train --policy.type=act` on ROOT (the recipe of
   docs/inference.md; offline: no pretrained ResNet weights, no hub, no wandb) for `--steps` steps; every step's
   loss read off its log and checked finite.

Prints one JSON line (`result: {...}`) with the figures; exit 1 when a check fails (the message says which).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def check_dataset(repo_id: str, root: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    ds = LeRobotDataset(repo_id, root=root)
    state_shape = tuple(meta.features["observation.state"]["shape"])
    action_shape = tuple(meta.features["action"]["shape"])
    (video_key,) = meta.video_keys
    h, w, c = meta.features[video_key]["shape"]
    problems = []
    if len(ds) != meta.total_frames or ds.num_episodes != meta.total_episodes:
        problems.append(f"len {len(ds)} / episodes {ds.num_episodes}, info.json says {meta.total_frames} / "
                        f"{meta.total_episodes}")
    for i in range(len(ds)):
        item = ds[i]
        shapes = (tuple(item["observation.state"].shape), tuple(item["action"].shape), tuple(item[video_key].shape))
        if shapes != (state_shape, action_shape, (c, h, w)):
            problems.append(f"frame {i}: shapes {shapes}, declared {state_shape}, {action_shape}, {(c, h, w)}")
            break
        if not isinstance(item["task"], str) or not item["task"]:
            problems.append(f"frame {i}: no task")
            break
    lengths = [int(x) for x in ds.meta.episodes["length"]]
    decoded = []
    for e, n in enumerate(lengths):
        stamps = [k / meta.fps for k in range(n)]
        frames = ds._query_videos({video_key: stamps}, e)[video_key]
        decoded.append(int(frames.shape[0]))
    if decoded != lengths:
        problems.append(f"decoded frames per episode {decoded}, lengths {lengths}")
    if problems:
        raise SystemExit("lerobot_act: dataset check failed: " + "; ".join(problems))
    return dict(episodes=ds.num_episodes, frames=len(ds), fps=meta.fps, robot_type=meta.robot_type,
                tasks=len(meta.tasks), state_shape=list(state_shape), action_shape=list(action_shape),
                video_key=video_key, video_shape=[c, h, w], decoded_frames=sum(decoded))


def recipe(repo_id: str, root: str, *, steps: int, batch_size: int, out: str, device: str = "cpu") -> list[str]:
    """LeRobot's own ACT training on the dataset (docs/inference.md): its `lerobot-train` command, offline (no
    pretrained ResNet download, no hub, no wandb)."""
    return [str(Path(sys.executable).with_name("lerobot-train")), f"--dataset.repo_id={repo_id}",
            f"--dataset.root={root}", "--policy.type=act", f"--policy.device={device}", "--policy.push_to_hub=false",
            "--policy.pretrained_backbone_weights=null", f"--steps={steps}", f"--batch_size={batch_size}",
            "--save_checkpoint=false", "--wandb.enable=false", "--num_workers=0", "--log_freq=1", f"--output_dir={out}"]


def train_act(repo_id: str, root: str, *, steps: int, batch_size: int, out: str) -> dict:
    """Runs `recipe` and reads its per-step losses off its log."""
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    t0 = time.perf_counter()
    result = subprocess.run(recipe(repo_id, root, steps=steps, batch_size=batch_size, out=out), env=env,
                            capture_output=True, text=True)
    log = result.stdout + result.stderr
    losses = [float(x) for x in re.findall(r"step:\d+ .*?loss:([-+0-9.eE]+)", log)]
    if result.returncode or len(losses) != steps or "End of training" not in log:
        raise SystemExit(f"lerobot_act: lerobot-train failed (exit {result.returncode}, {len(losses)} of {steps} "
                         f"steps logged):\n" + log[-3000:])
    if not all(math.isfinite(x) for x in losses):
        raise SystemExit(f"lerobot_act: ACT losses not finite: {losses}")
    params = re.search(r"num_learnable_params=(\d+)", log)
    return dict(act_steps=len(losses), act_losses=losses, act_s=round(time.perf_counter() - t0, 1),
                act_params=int(params.group(1)) if params else None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/lerobot_act.py", description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="the LeRobot dataset's root (python -m inference.lerobot --out)")
    p.add_argument("--repo-id", default=None, help="default: local/<root folder name>")
    p.add_argument("--steps", type=int, default=5, help="ACT training steps (default 5; 0: the dataset check only)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--output-dir", default=None, help="lerobot-train's output folder (default: a temporary one)")
    args = p.parse_args(argv)
    repo_id = args.repo_id or f"local/{Path(args.root).resolve().name}"
    result = check_dataset(repo_id, args.root)
    if args.steps:
        with tempfile.TemporaryDirectory() as tmp:
            out = args.output_dir or os.path.join(tmp, "act")
            result |= train_act(repo_id, args.root, steps=args.steps, batch_size=args.batch_size, out=out)
    print("result: " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
