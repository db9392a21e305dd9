"""What a benchmark result consumed, as digests: the code it ran, the files it read, the library versions.

A result (an ablation cell, a stage of the backbone's pretraining) is stored under a key made of these, so that a
rerun reuses it exactly when nothing it consumed has changed, and recomputes it when anything did.

- Code: `code_digest(entries)` hashes the *normalised source* of every package module the entry modules import,
  transitively (imports inside functions included, so the closure is a superset of what runs). Normalised: the
  module's syntax tree without docstrings, dumped without line numbers, so that comments, docstrings and layout
  never change a key while any change to what the code does (a statement, a constant, an argument) does. The one
  exception: the config schema (`SCHEMA_MODULES`) enters without its fields' defaults, because a result's key
  carries the config it was run with, resolved (every default in it): a default the result does not use (a
  setting inert for its variant, pruned from the resolved config) must not change its key.
- Files: `files_digest(paths)` hashes their bytes (the shards a result trained or was evaluated on, the weights
  of a backbone folder).
- Versions: `versions()` the libraries whose numerics a result depends on.

Why a digest of the source rather than a version number bumped by hand: a missed bump serves stale results
silently, and a test can only catch a missed bump by hashing the source anyway; the digest is that check, applied.
"""

from __future__ import annotations

import ast
import hashlib
import json
from functools import lru_cache
from importlib import metadata
from pathlib import Path

from core import atomic

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "model", "data", "checkpoints", "inference", "evaluation", "train", "bench")
# The config schema: its dataclass fields' defaults enter a key through the resolved config, not through the code.
SCHEMA_MODULES = ("core.config",)
LIBRARIES = ("torch", "diffusers", "transformers", "numpy", "opencv-python-headless", "safetensors")


def digest(value) -> str:
    """A short stable digest of a JSON-able value (dict keys sorted)."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def module_path(name: str, root: Path = ROOT) -> Path | None:
    """The source file of package module `name` under `root` (a module file or a package's __init__.py)."""
    base = root.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _strip_docstrings(tree: ast.AST) -> None:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                node.body = node.body[1:] or [ast.Pass()]


def _strip_field_defaults(tree: ast.Module) -> None:
    """The defaults of every annotated class attribute (a dataclass field) replaced by nothing."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef):
            for stmt in node.body:
                if isinstance(stmt, ast.AnnAssign):
                    stmt.value = None


def normalised_source(name: str, root: Path = ROOT) -> str:
    """The syntax tree of module `name` without docstrings (and, for the schema, without field defaults), dumped:
    what the module does, not how it is commented or laid out."""
    tree = ast.parse(module_path(name, root).read_text(encoding="utf-8"))
    _strip_docstrings(tree)
    if name in SCHEMA_MODULES:
        _strip_field_defaults(tree)
    return ast.dump(tree, annotate_fields=True, include_attributes=False)


def _package_modules(name: str, level: int, module: str, is_package: bool, root: Path) -> list[str]:
    """The package modules an import statement can load (the module and its parent packages)."""
    if level:  # relative: from the importing module's package
        parts = module.split(".") if is_package else module.split(".")[:-1]
        parts = parts[:len(parts) - (level - 1)]
        name = ".".join(parts + ([name] if name else []))
    found = []
    parts = name.split(".")
    for i in range(1, len(parts) + 1):
        candidate = ".".join(parts[:i])
        if parts[0] in PACKAGES and module_path(candidate, root):
            found.append(candidate)
    return found


def imports_of(module: str, root: Path = ROOT) -> set[str]:
    """The package modules `module` imports anywhere in its source (at its top or inside functions)."""
    path = module_path(module, root)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.update(_package_modules(alias.name, 0, module, is_package, root))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            found.update(_package_modules(base, node.level, module, is_package, root))
            for alias in node.names:  # `from data import synthetic`: a submodule, when there is one
                sub = f"{base}.{alias.name}" if base else alias.name
                found.update(m for m in _package_modules(sub, node.level, module, is_package, root)
                             if m.endswith(alias.name))
    return found


def closure(entries: tuple[str, ...] | list[str], root: Path = ROOT) -> list[str]:
    """Every package module the entry modules load, transitively, with their parent packages; sorted."""
    seen: set[str] = set()
    todo = list(entries)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        if module_path(name, root) is None:
            raise ValueError(f"{name}: no such module under {root}")
        seen.add(name)
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        todo.extend(m for m in [*parents, *imports_of(name, root)] if m not in seen)
    return sorted(seen)


def code_digests(entries: tuple[str, ...] | list[str], root: Path = ROOT) -> dict[str, str]:
    """{module: digest of its normalised source} over the closure of `entries`."""
    return {name: _module_digest(name, root) for name in closure(entries, root)}


def _module_digest(name: str, root: Path) -> str:
    path = module_path(name, root)
    return _cached_digest(name, str(root), path.stat().st_mtime_ns, path.stat().st_size)


@lru_cache(maxsize=None)
def _cached_digest(name: str, root: str, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(normalised_source(name, Path(root)).encode()).hexdigest()[:20]


def code_digest(entries: tuple[str, ...] | list[str], root: Path = ROOT) -> str:
    """One digest of the code `entries` run (see the module docstring)."""
    return digest(code_digests(entries, root))


def changed_modules(before: dict[str, str], now: dict[str, str]) -> list[str]:
    """The modules whose digest differs between two `code_digests`, added and removed ones included."""
    return sorted(m for m in set(before) | set(now) if before.get(m) != now.get(m))


def files_digest(paths: list[Path] | tuple[Path, ...], *, relative_to: Path | None = None) -> str:
    """A digest of the files' names (relative to `relative_to`, else their own names) and bytes."""
    h = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        name = path.relative_to(relative_to).as_posix() if relative_to else path.name
        h.update(name.encode() + b"\0")
        atomic.stream_into(h, path)
        h.update(b"\0")
    return h.hexdigest()[:20]


def folder_digest(folder: Path, suffixes: tuple[str, ...] = (".tar", ".safetensors", ".json", ".txt", ".model")) -> str:
    """A digest of every file under `folder` with one of `suffixes` (names relative to it, and bytes), ignoring the
    output marker and the report files a folder may carry beside its data."""
    folder = Path(folder)
    paths = [p for p in folder.rglob("*") if p.is_file() and p.suffix in suffixes
             and not p.name.startswith(".") and p.name not in ("report.json", "README.md")]
    if not paths:
        raise ValueError(f"{folder}: no files to digest")
    return files_digest(paths, relative_to=folder)


def versions() -> dict[str, str]:
    """The installed versions of the libraries whose numerics a result depends on, and the kernels torch runs on
    this machine (`kernels`: the CPU's vector extension torch dispatches to, AVX2 or AVX512, and the GPU's name when
    one is used): the same code and data train to other weights on another kernel set, so a cell computed on one
    machine is not served on another."""
    import torch

    found = {}
    for name in LIBRARIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
    found["kernels"] = f"cpu {torch.backends.cpu.get_cpu_capability()}, {gpu}"
    return found
