"""Model references: a local directory, or a hub id resolved to its snapshot directory in huggingface_hub's cache.

A reference is one of
- a local directory (absolute, relative, `~`): used as it is;
- a hub id `ORG/NAME`, optionally with a folder inside the repository and a revision:
  `ORG/NAME[/SUB/FOLDER][@REVISION]` (a branch, tag or commit; a `revision=` argument says the same).

A hub id is resolved through huggingface_hub's cache exactly as `hf download` / `huggingface-cli download`
/ `snapshot_download` leave it (`$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`:
`models--ORG--NAME/{refs/REVISION, snapshots/<commit>/...}`), read at call time, so that a job started
with `HF_HUB_OFFLINE=1` on a compute node without internet reads what a login node fetched. Online, the
missing files are downloaded (only `allow_patterns`, e.g. the CLIP folders of a 14B image-to-video
repository, not its transformer). Everything is then loaded from directories: no `from_pretrained(repo_id,
subfolder=...)`, whose probes of the hub (transformers' AutoTokenizer looks for a `config.json` the
tokenizer folder does not have) fail offline on a snapshot-only cache.

A reference that resolves to nothing raises `ConfigError` with one line naming the key, the id, the cache
and the command that fetches it.
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass
from pathlib import Path

from core.config_io import ConfigError

# ORG/NAME as the hub spells repo ids (letters, digits, - _ .), then optional /folders, then @revision.
# Weights of other frameworks, which a PyTorch run never reads (left out of a download).
OTHER_FRAMEWORKS = ["*.h5", "*.msgpack", "*.onnx", "*.onnx_data", "*.tflite", "*.ot", "*.mlmodel", "*.gguf"]
_HUB_REF = re.compile(r"^(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?P<sub>(?:/[\w.-]+)*)/?(?:@(?P<rev>[^@\s]+))?$")


@dataclass(frozen=True)
class HubRef:
    repo_id: str
    subfolder: str = ""
    revision: str | None = None

    def __str__(self) -> str:
        text = self.repo_id + (f"/{self.subfolder}" if self.subfolder else "")
        return text + (f"@{self.revision}" if self.revision else "")


def _truthy(value: str | None) -> bool:
    return (value or "").strip().upper() in {"1", "ON", "YES", "TRUE"}


def offline() -> bool:
    """HF_HUB_OFFLINE, read now (huggingface_hub reads it once, at import)."""
    from huggingface_hub import constants

    return _truthy(os.environ.get("HF_HUB_OFFLINE")) or bool(constants.HF_HUB_OFFLINE)


def hub_cache_dir() -> Path:
    """The hub cache that `hf download` fills: $HF_HUB_CACHE, else $HF_HOME/hub, else huggingface_hub's default."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    from huggingface_hub import constants

    return Path(constants.HF_HUB_CACHE)


def parse_hub_ref(ref: str, revision: str | None = None) -> HubRef | None:
    """`ORG/NAME[/SUB][@REV]` -> HubRef, or None when `ref` cannot be a hub id (a path such as /x, ./x, ~/x)."""
    if ref.startswith(("/", ".", "~")) or "\\" in ref:
        return None
    match = _HUB_REF.match(ref)
    if match is None:
        return None
    rev = match["rev"]
    if rev and revision and rev != revision:
        raise ConfigError(f"{ref}: revision @{rev} differs from the revision setting {revision!r}")
    return HubRef(match["repo"], match["sub"].strip("/"), rev or revision)


def fetch_command(ref: HubRef) -> str:
    rev = f" --revision {ref.revision}" if ref.revision else ""
    return f"hf download {ref.repo_id}{rev} (huggingface_hub < 1.0: huggingface-cli download {ref.repo_id}{rev})"


def _snapshot(ref: HubRef, *, what: str, allow_patterns: list[str] | None, ignore_patterns: list[str] | None) -> Path:
    """The snapshot directory of `ref` in the cache (downloading what is missing when online)."""
    from huggingface_hub import errors, snapshot_download

    cache, is_offline = hub_cache_dir(), offline()
    missing = f"{what}: {ref} is not a local directory, and as a hub id it is not in the " \
              f"{'offline ' if is_offline else ''}" \
              f"hub cache {cache}; fetch it on a machine with internet into that cache: {fetch_command(ref)}"
    try:
        return Path(snapshot_download(ref.repo_id, revision=ref.revision, cache_dir=cache, local_files_only=is_offline,
                                      allow_patterns=allow_patterns, ignore_patterns=ignore_patterns))
    except getattr(errors, "IncompleteSnapshotError", ()) as e:
        # A partial download (`hf download ID --include ...`): usable when it holds what the run reads, which
        # the caller checks file by file (model/sources.py names what is missing).
        if getattr(e, "snapshot_path", None):
            return Path(e.snapshot_path)
        raise ConfigError(f"{missing} (the cached snapshot is incomplete: {str(e).split('. ')[0]})") from None
    except errors.LocalEntryNotFoundError:
        raise ConfigError(missing) from None
    except (errors.RepositoryNotFoundError, errors.RevisionNotFoundError, errors.GatedRepoError,
            errors.HFValidationError) as e:
        raise ConfigError(f"{what}: {ref}: {type(e).__name__}: {str(e).splitlines()[0]}") from None
    except errors.HfHubHTTPError as e:
        raise ConfigError(f"{what}: {ref}: the hub answered {str(e).splitlines()[0]}, and it is not in the hub cache "
                          f"{cache}") from None


@functools.lru_cache(maxsize=64)
def _resolve_cached(ref: str, revision: str | None, what: str, patterns: tuple[str, ...] | None,
                    ignore: tuple[str, ...] | None, cache: str, is_offline: bool) -> Path:
    hub = parse_hub_ref(ref, revision)
    if hub is None:
        raise ConfigError(f"{what}: {ref} is not a directory")
    wanted = [*patterns, f"{hub.subfolder}/*"] if patterns and hub.subfolder else list(patterns) if patterns else None
    root = _snapshot(hub, what=what, allow_patterns=wanted, ignore_patterns=list(ignore) if ignore else None)
    path = root / hub.subfolder if hub.subfolder else root
    if not path.is_dir():
        raise ConfigError(f"{what}: {ref}: the snapshot {root} has no folder {hub.subfolder}/")
    return path


def resolve(ref: str | Path, *, what: str, revision: str | None = None, allow_patterns: list[str] | None = None,
            ignore_patterns: list[str] | None = None) -> Path:
    """The local directory a model reference names (see the module doc); ConfigError naming `what` if none.

    A path that exists must be a directory; anything else that reads as `ORG/NAME[/SUB][@REV]` is looked
    up in the hub cache (offline with HF_HUB_OFFLINE=1), downloading `allow_patterns` (all files if None; the
    folder a reference names inside its repository is always included) when online."""
    text = str(ref)
    local = Path(text).expanduser()
    if local.exists() or parse_hub_ref(text) is None:
        if not local.is_dir():
            raise ConfigError(f"{what}: {text} is not a directory"
                              + ("" if local.exists() else " (nor a hub id ORG/NAME)"))
        if revision:
            raise ConfigError(f"{what}: {text} is a local directory; a revision ({revision}) applies to hub ids only")
        return local
    return _resolve_cached(text, revision, what, tuple(allow_patterns) if allow_patterns else None,
                           tuple(ignore_patterns) if ignore_patterns else None, str(hub_cache_dir()), offline())

