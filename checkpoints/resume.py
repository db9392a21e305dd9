"""Which checkpoint a run continues from (`train.resume`), and the one rule that says whether it may.

The rule: the run's resolved config is compared key by key with the config.yaml the checkpoint recorded.

- keys a resumed run may change (`core.config.RESUMABLE_CHANGES`: max_steps, devices, paths to the frozen
  weights, checkpoint/eval/logging settings) and where the run sits (`core.config.LOCATION`: train.output_dir,
  train.name) are skipped, so a run directory can move and a checkpoint can seed a new one; except where such a
  key is the horizon of a schedule that decays over it (`core.config.HORIZONS`: train.max_steps under
  optim.schedule=cosine), which must be equal, so that the resumed run is the uninterrupted one;
- a key the checkpoint's config.yaml lacks (it was written before the key existed) is taken at its declared
  old-behaviour value (`core.config.PREDATING`);
- every other key must be equal. The same comparison that decides also explains: a refusal names each key
  that differs with both values.

`train.resume=auto` continues from the newest complete checkpoint of the run directory, `never` starts afresh
(refused where checkpoints of an earlier run would mix with the new one), a path resumes from that checkpoint;
a checkpoint of another run directory seeds a new, empty one (recorded as `seeded_from`): checkpoints/checkpointer.py
`resume_point` applies these.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from checkpoints import state as ckpt
from checkpoints.state import CheckpointError
from core.config import HORIZONS, LOCATION, PREDATING, RESUMABLE_CHANGES, Config
from core.config_io import yaml_text

SHOWN = 4  # differing keys named in a refusal (then "and N more")


def flat(tree: dict, prefix: str = "") -> dict:
    """{'optim.lr': 1e-5, ...} of a nested config dict (an empty dict is a value)."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _free(key: str) -> bool:
    return any(key == f or key.startswith(f + ".") for f in RESUMABLE_CHANGES + LOCATION)


def _horizon_of(key: str, ours: dict) -> str | None:
    """The schedule `key` is the horizon of in the run `ours` (flat), e.g. "optim.schedule=cosine", or None."""
    found = [f"{k}={v}" for k, v in HORIZONS.get(key, {}).items() if ours.get(k) == v]
    return " and ".join(found) or None


def differences(ours: dict, theirs: dict) -> list[str]:
    """What keeps a run (`ours`, flat) from resuming a checkpoint of `theirs` (flat), one phrase per key."""
    out = []
    for key in sorted(ours.keys() | theirs.keys()):
        horizon = _horizon_of(key, ours)
        if horizon and key in theirs and ours.get(key) != theirs[key]:
            out.append(f"{key} ({ours.get(key)!r} here, {theirs[key]!r} there; the horizon of {horizon}: the "
                       "learning rates from here on would not be the uninterrupted run's; train.stop_after_steps "
                       "stops a run earlier)")
            continue
        if _free(key):
            continue
        if key not in theirs:
            if key in PREDATING:
                if ours[key] != PREDATING[key]:
                    out.append(f"{key} ({ours[key]!r} here; the checkpoint predates the key; "
                               f"{key}={PREDATING[key]} behaves as it did)")
            else:
                out.append(f"{key} ({ours[key]!r} here; the checkpoint has no such key)")
        elif key not in ours:
            out.append(f"{key} (no such key here, {theirs[key]!r} there)")
        elif ours[key] != theirs[key]:
            out.append(f"{key} ({ours[key]!r} here, {theirs[key]!r} there)")
    return out


def recorded_config(path: Path) -> dict:
    """The resolved config a checkpoint was written with (its config.yaml), flat."""
    try:
        config = yaml.safe_load((path / "config.yaml").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path}: no config.yaml, so which run it belongs to cannot be told") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise CheckpointError(f"checkpoint {path}: config.yaml unreadable ({type(e).__name__}: {e})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"checkpoint {path}: config.yaml does not hold a config")
    return flat(config)


def check_same_run(cfg: Config, path: Path) -> None:
    """Refuse a checkpoint that `cfg` may not continue, naming what differs."""
    ours = flat(yaml.safe_load(yaml_text(cfg)))  # through YAML, as config.yaml was written
    found = differences(ours, recorded_config(path))
    if found:
        more = f" and {len(found) - SHOWN} more" if len(found) > SHOWN else ""
        raise CheckpointError(
            f"train.resume: checkpoint {path} is from another run; it differs in {', '.join(found[:SHOWN])}{more}: "
            "set them back to continue it, or start a new run in another, empty train.output_dir")


def find_resume(cfg: Config, run_dir: Path, resume: str) -> Path | None:
    """The checkpoint to resume from for `resume` = auto | never | PATH, checked against the run's config."""
    if resume == "never":
        return None
    if resume == "auto":
        found = ckpt.complete_checkpoints(run_dir)
        if not found:
            return None
        path = found[-1].path
    else:
        path = Path(resume)
        if not ckpt.is_complete(path):
            raise CheckpointError(
                f"train.resume: {path} is not a complete checkpoint (step-NNNNNNNN with meta.json and dcp/)")
    ckpt.read_meta(path)  # a checkpoint of this package's format
    check_same_run(cfg, path)
    return path
