"""Export format for inference packages, and the loader that rebuilds the model from it.

An export is a directory:
    model.safetensors   trainable weights of the conditioned model. The parts copied from VACE keep
                        diffusers' names (`vace_blocks.N.*`, `vace_patch_embedding.*`) and load into
                        a plain `WanVACETransformer3DModel`; the new parts sit under `cond_attn.*`,
                        `cond_tokens.*`, `task_encoder.*`, `embodiment_encoder.*`.
    club.safetensors    the CLUB estimator q(z_emb | z_task) (diagnostics: the MI bound).
    config.json         format version, `model` and `club`: the config sections (core.config ModelConfig,
                        ClubConfig) the model and the estimator were built from, which the loader rebuilds
                        them from; the backbone's diffusers config and the sha256 of its weights (checked
                        against the backbone rebuilt), the conditioning modules' version, the sampler
                        defaults (core.config.SamplerConfig: diffusers' WanVACEPipeline's, or the run's
                        `sampler`), training summary, `trained_clip` (the clip size, frame count and fps
                        the model was trained at: inference.translate and evaluation.evaluate warn on another,
                        with its cost, data/fitness.py), and `files`: the size and sha256 of each weights
                        file, checked whenever the export is loaded (a copy cut short or a flipped byte is
                        refused in one line naming the file).
Written into a temporary sibling directory and renamed when complete, so a reader never sees half; the folder
is claimed first (core.outputs: a folder holding anything but an earlier export is refused, an earlier export
is replaced and the command says so).

Format version 4 is the one this package writes and reads (the `model` and `club` configs; since version 3,
`files`: each weights file's size and sha256, checked at load); earlier versions (3: the settings read back from
the modules) are refused in one line naming the version, as an export of another format is: export the
checkpoint again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from core.atomic import sha256_of, stream_into
from core.cli import UserError
from core.config import ClubConfig, ModelConfig, SamplerConfig
from core.config_io import config_hash
from core.outputs import claim_whole
from model import build
from model.club import CLUBEstimator
from model.conditioned import CONDITIONING_VERSION, ConditionedVACE
from model.frozen import FrozenModels

FORMAT = "xembody-export"
FORMAT_VERSION = 4
READ_VERSIONS = (FORMAT_VERSION,)
FILES = ("config.json", "model.safetensors", "club.safetensors")
WEIGHTS_FILES = ("model.safetensors", "club.safetensors")  # what config.json `files` records and load checks

WRITER = "checkpoints.export"  # the name an export folder's output marker carries (core/outputs.py)


class ExportError(UserError):
    """An export that cannot be used: damaged, of another format or version, or trained against another backbone."""


def _unmarked_export(folder: Path) -> bool:
    """An export written before exports carried output markers (a resumed run's own export/, say)."""
    try:
        return json.loads((folder / "config.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _public_config(config) -> dict:
    """A diffusers config without its private entries (`_name_or_path`, `_class_name`, ...), JSON-ready."""
    return json.loads(json.dumps({k: v for k, v in dict(config).items() if not k.startswith("_")}, default=list))


def trained_clip(data) -> dict:
    """What an export records of the clips it was trained on (`trained_clip`), from a run's DataConfig."""
    return dict(num_frames=data.num_frames, height=data.height, width=data.width, fps=data.fps)


def write_export(
    out_dir: str | Path,
    *,
    model: ConditionedVACE,
    club: CLUBEstimator,
    model_config: ModelConfig,
    club_config: ClubConfig,
    training: dict,
    weights: dict[str, torch.Tensor] | None = None,
    sampler: SamplerConfig | None = None,
    clip: dict | None = None,
) -> Path:
    """Write an export of `model` and `club`, built from `model_config` and `club_config` (model.build): recorded as
    they are, the loader rebuilds both from them.

    `weights` are the trainable weights when the model's own are sharded (from
    checkpoints.state.full_trainable_weights); by default they are read from the model. `sampler` is the sampler
    the export records as its default (SamplerConfig's defaults when none). `clip` is the clip the model was trained
    at (`trained_clip`); an export written without one (a model not trained here) records none and its users cannot
    compare sizes.
    """
    out_dir = Path(out_dir)
    if weights is None:
        weights = model.trainable_state_dict()
    weights = {k: v.detach().float().contiguous().cpu() for k, v in weights.items()}
    club_weights = {k: v.detach().float().contiguous().cpu() for k, v in club.state_dict().items()}
    config = dict(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        model=dataclasses.asdict(model_config),
        club=dataclasses.asdict(club_config),
        backbone=dict(transformer_config=_public_config(model.backbone.config),
                      weights_hash=build.weights_hash(model.backbone)),
        conditioning=dict(version=CONDITIONING_VERSION),
        sampler=dict(dataclasses.asdict(sampler or SamplerConfig()), vace_scale=model_config.vace_scale),
        training=training,
        trained_clip=clip,
    )
    with claim_whole(out_dir, writer=WRITER, identity=config_hash(config), adopt=_unmarked_export) as tmp:
        save_file(weights, tmp / "model.safetensors", metadata={"format": FORMAT})
        save_file(club_weights, tmp / "club.safetensors", metadata={"format": FORMAT})
        config["files"] = {name: file_record(tmp / name) for name in WEIGHTS_FILES}
        (tmp / "config.json").write_text(json.dumps(config, indent=2, default=str))
        (tmp / "README.md").write_text(_model_card(config, weights))
    return out_dir


def file_record(path: Path) -> dict:
    """What config.json `files` records of a file: its size and sha256."""
    return dict(bytes=path.stat().st_size, sha256=sha256_of(path))


def check_files(export_dir: str | Path, config: dict) -> None:
    """ExportError, one line naming the file, unless every weights file is as config.json `files` records it."""
    export_dir = Path(export_dir)
    for name, want in (config.get("files") or {}).items():
        path = export_dir / name
        size = path.stat().st_size
        if size != want["bytes"]:
            how = "truncated" if size < want["bytes"] else "longer than it was written"
            raise ExportError(f"{path}: {how} ({size} bytes, config.json files records {want['bytes']}); the export "
                             "is damaged: copy it again or export it again (python -m checkpoints.export)")
        actual = sha256_of(path)
        if actual != want["sha256"]:
            raise ExportError(f"{path}: damaged, its {actual[:19]}... is not the {want['sha256'][:19]}... config.json "
                             "files records; copy it again or export it again (python -m checkpoints.export)")


def _weights(path: Path) -> dict[str, torch.Tensor]:
    """A safetensors file's tensors; ExportError naming the file when it does not parse (cut short, say)."""
    try:
        return load_file(path)
    except SafetensorError as exc:
        raise ExportError(f"{path}: not a readable safetensors file ({' '.join(str(exc).split())}); the export is "
                         "damaged: copy it again or export it again (python -m checkpoints.export)") from None


def _model_card(config: dict, weights: dict) -> str:
    bb, m, t = config["backbone"], config["model"], config["training"]
    copied = sum(v.numel() for k, v in weights.items() if k.startswith(("vace_blocks.", "vace_patch_embedding.")))
    new = sum(v.numel() for v in weights.values()) - copied
    return f"""# Conditioned Wan2.1-VACE: task and embodiment encoders + adapter

Trained parts of a disentangled cross-embodiment video editing model (xembody export format
v{config['format_version']}). The frozen backbone is not included: it is the diffusers
Wan2.1-VACE model `{m['pretrained'] or m['preset']}` (preset `{m['preset']}`), with the CLIP
vision encoder `{m['image_encoder']}`.

- `model.safetensors`: {copied:,} parameters copied from VACE and trained (`vace_blocks.N.*`,
  `vace_patch_embedding.*`, diffusers' names: they load into a plain `WanVACETransformer3DModel`) and
  {new:,} new ones (`cond_attn.*` decoupled cross-attention, injected by `{m['injection']}`, `cond_tokens.*`, \
`task_encoder.*`,
  `embodiment_encoder.*`).
- `club.safetensors`: the CLUB estimator q(z_emb | z_task), for diagnostics.
- `config.json`: the model and CLUB configs it was built from and is rebuilt from, the backbone's config and
  weights hash (`{bb['weights_hash']}`): embed_dim {m['embed_dim']}, \
{m['num_cond_tokens']} condition tokens per embedding, VACE scale
  {m['vace_scale']}; conditioning modules version {config['conditioning']['version']}; trained on clips of
  {_clip_text(config.get('trained_clip'))}; the sampler defaults
  (diffusers' WanVACEPipeline: {config['sampler']['scheduler']}, {config['sampler']['steps']} steps, guidance
  {config['sampler']['guidance_scale']}, shift {config['sampler']['shift']}, Wan's negative prompt).

Load with `inference.load(dir, device="cuda")` (or `checkpoints.export.load_exported(dir, pretrained=...,
image_encoder=...)`).
Training: {json.dumps({k: v for k, v in t.items() if k != 'final_metrics'}, default=str)}
"""


def _clip_text(clip: dict | None) -> str:
    if not clip:
        return "an unrecorded size"
    return f"{clip['num_frames']} frames at {clip['height']}x{clip['width']}, {clip['fps']:g} fps"


# The config sections an export records as they were built (section: its schema), and what else it must hold.
_SECTIONS = dict(model=ModelConfig, club=ClubConfig, sampler=SamplerConfig)
_REQUIRED = ("backbone.transformer_config", "backbone.weights_hash", "conditioning.version", "sampler.vace_scale",
             *(f"{section}.{f.name}" for section, schema in _SECTIONS.items() for f in dataclasses.fields(schema)),
             *(f"files.{name}" for name in WEIGHTS_FILES))


def read_export_config(export_dir: str | Path) -> dict:
    """The checked config.json of a complete export; FileNotFoundError / ExportError naming what is missing."""
    export_dir = Path(export_dir)
    if not export_dir.is_dir():
        raise FileNotFoundError(f"{export_dir}: no such export directory")
    if not (export_dir / "config.json").is_file():
        raise FileNotFoundError(f"{export_dir}: not an export (no config.json)")
    missing = [name for name in FILES if not (export_dir / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{export_dir}: not a complete export, missing {', '.join(missing)} "
                                f"(an export holds {', '.join(FILES)})")
    path = export_dir / "config.json"
    try:
        config = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{path}: not JSON ({exc})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise ExportError(
            f"{path}: format {config.get('format') if isinstance(config, dict) else None!r} is not {FORMAT!r}")
    version = config.get("format_version")
    if version not in READ_VERSIONS:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        again = "" if newer else "; export its checkpoint again (python -m checkpoints.export)"
        raise ExportError(f"{path}: format_version {version!r} is {'newer than' if newer else 'not'} the one this "
                          f"package reads ({FORMAT!r} version {' or '.join(map(str, READ_VERSIONS))}){again}")
    absent = [k for k in _REQUIRED if k.split(".", 1)[1] not in (config.get(k.split(".")[0]) or {})]
    if absent:
        raise ExportError(f"{path}: format_version {version} but no {', '.join(absent)}")
    known = {section: {f.name for f in dataclasses.fields(schema)} for section, schema in _SECTIONS.items()}
    known["sampler"].add("vace_scale")
    unknown = [f"{section}.{k}" for section, names in known.items() for k in config[section] if k not in names]
    if unknown:
        raise ExportError(f"{path}: {', '.join(unknown)}: not a setting this package knows (an export of a newer one?)")
    version = config["conditioning"]["version"]
    if version != CONDITIONING_VERSION:
        raise ExportError(f"{path}: conditioning modules of version {version}, this package builds version "
                         f"{CONDITIONING_VERSION}")
    return config


def export_hash(export_dir: str | Path) -> str:
    """sha256 of an export's config.json and model.safetensors: what identifies the model it rebuilds (not the
    files' checksums, config.json `files`, which say whether the files are whole)."""
    digest = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        stream_into(digest, Path(export_dir) / name)
    return "sha256:" + digest.hexdigest()


# How training ran the model, not what it is: an export is rebuilt with these settings' defaults.
_HOW_IT_RAN = ("activation_checkpointing", "compile", "attention_backend")


def export_model_config(config: dict, *, pretrained: str | None = None, image_encoder: str | None = None,
                        dtype: torch.dtype = torch.float32) -> ModelConfig:
    """The model config an export was built from (config.json `model`), to rebuild it with the backbone in `dtype`.
    A path given here replaces the recorded reference with its revision (and, for the image encoder, the recorded
    processor override)."""
    m = dict(config["model"], backbone_dtype=str(dtype).removeprefix("torch."))
    m.update({f.name: f.default for f in dataclasses.fields(ModelConfig) if f.name in _HOW_IT_RAN})
    if pretrained:
        m.update(pretrained=pretrained, pretrained_revision=None)
    if image_encoder:
        m.update(image_encoder=image_encoder, image_encoder_revision=None, image_processor=None)
    return ModelConfig(**m)


def frozen_identity(config: dict) -> dict:
    """What an export's frozen models are: the model settings they are built from and the backbone's record."""
    return dict(config["backbone"], **{k: config["model"][k] for k in build.FROZEN_SETTINGS})


def load_exported(
    export_dir: str | Path,
    *,
    pretrained: str | None = None,
    image_encoder: str | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> tuple[ConditionedVACE, CLUBEstimator, FrozenModels]:
    """Rebuild (conditioned model, CLUB estimator, frozen encoders) from an export plus the backbone.

    `pretrained` / `image_encoder` default to the paths recorded at export time; a tiny-preset export
    rebuilds its backbone from the recorded seed.
    """
    export_dir = Path(export_dir)
    config = read_export_config(export_dir)
    check_files(export_dir, config)  # before anything is built: a damaged copy is refused at once
    bb = config["backbone"]
    m = export_model_config(config, pretrained=pretrained, image_encoder=image_encoder, dtype=dtype)
    backbone, frozen = build.frozen_models(m, torch.device(device))
    expected, actual = bb["transformer_config"], _public_config(backbone.config)
    diff = sorted(k for k in expected.keys() | actual.keys() if expected.get(k) != actual.get(k))
    if diff:
        raise ExportError(f"{export_dir}: the backbone differs from the one trained against in {diff}")
    model = build.conditioned_model(m, backbone, frozen, torch.device(device))
    expected_hash, actual_hash = bb["weights_hash"], build.weights_hash(model.backbone)
    where = m.pretrained or f"the {m.preset} preset (seed {m.seed})"
    if expected_hash != actual_hash:
        raise ExportError(f"{export_dir}: the backbone {where} has weights {actual_hash}, the export was trained "
                         f"against {expected_hash} (config.json backbone.weights_hash)")
    weights = _weights(export_dir / "model.safetensors")
    expected = {k: v.shape for k, v in model.trainable_state_dict().items()}
    missing, unexpected = sorted(expected.keys() - set(weights)), sorted(set(weights) - expected.keys())
    if missing or unexpected:
        raise ExportError(f"{export_dir}/model.safetensors: missing {missing[:5]}, unexpected {unexpected[:5]}")
    shaped = [f"{k} {list(v.shape)} (built: {list(expected[k])})" for k, v in sorted(weights.items())
              if v.shape != expected[k]]
    if shaped:
        raise ExportError(f"{export_dir}/model.safetensors: {len(shaped)} weights differ in shape from the model "
                          f"config.json `model` builds with these frozen encoders: {', '.join(shaped[:3])}")
    model.load_state_dict(weights, strict=False)
    club = build.club_estimator(m, ClubConfig(**config["club"]))
    club.load_state_dict(_weights(export_dir / "club.safetensors"))
    return model, club.to(device), frozen


def main(argv: list[str] | None = None) -> int:
    """python -m checkpoints.export RUN_OR_STEP_DIR --out DIR: an export from a training checkpoint."""
    from core.cli import refusing

    return refusing()(_main)(argv)


def _main(argv: list[str] | None) -> int:
    from checkpoints import state as ckpt
    from core.cli import Parser, fail
    from core.config import Config
    from core.config_io import load_config
    from core.outputs import OutputError, check

    parser = Parser(prog="python -m checkpoints.export", description=main.__doc__)
    parser.add_argument("source", help="a run directory (its newest complete checkpoint) or a step-N directory")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    source = Path(args.source)
    if ckpt.is_complete(source):
        path = source
    else:
        found = ckpt.complete_checkpoints(source)
        if not found:
            return fail(f"{source}: no complete checkpoint (neither a step-N directory nor a run with one)")
        path = found[-1].path
    try:
        check(args.out, writer=WRITER, adopt=_unmarked_export)  # refused before the model is built
    except OutputError as exc:
        return fail(f"--out {exc}")
    meta = ckpt.read_meta(path)
    cfg = load_config(Config, ["--config", str(path / "config.yaml")])
    model, _ = build.build(cfg.model, torch.device("cpu"))
    ckpt.load_trainable_weights(path, model)
    club = build.club_estimator(cfg.model, cfg.club)
    ckpt.load_estimator_weights(path, club)
    out = write_export(
        args.out, model=model, club=club, model_config=cfg.model, club_config=cfg.club,
        training=dict(num_steps=meta["step"], checkpoint=str(path),
                      samples_seen=meta["records"][ckpt.TRAIN_STATE].get("samples_seen")),
        sampler=cfg.sampler, clip=trained_clip(cfg.data),
    )
    print(f"exported weights: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
