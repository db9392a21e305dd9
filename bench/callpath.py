"""From `train/main.py` to the first optimizer step: which files and calls the control passes, and which files run.

    python -m bench.callpath [KEY=VALUE ...]

Writes 16 synthetic clips to a temporary folder, then runs `train/main.py --config configs/demo.yaml
train.max_steps=1 ...` in this process under a trace hook (calls only) until `TrainStep.__call__` is entered,
and prints the control path (the package's frames on the stack at that moment, outermost first: the files and
calls the control passes through from `main()` to the step) and every package file whose functions ran before
it, outside imports (what the run builds). Extra KEY=VALUE overrides go to the training command.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "model", "data", "checkpoints", "inference", "evaluation", "train", "bench")
FIRST_STEP = "TrainStep.__call__"


def _package_file(filename: str) -> str | None:
    try:
        relative = Path(filename).resolve().relative_to(ROOT)
    except ValueError:
        return None
    return str(relative) if relative.parts[0] in PACKAGES else None


def trace(argv: list[str]) -> tuple[list[tuple[str, str]], list[str]]:
    """(the control path as (file, function) pairs, the files whose functions ran) up to the first step."""
    spec = importlib.util.spec_from_file_location("train_main", ROOT / "train" / "main.py")
    entry = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(entry)
    outer = {spec.origin, __file__}
    ran: list[str] = []
    stack: list[tuple[str, str]] = []
    files: dict[str, str | None] = {}

    class Reached(BaseException):
        pass

    def tracer(frame, event, arg):
        if event != "call" or frame.f_code.co_name == "<module>":
            return None
        path = files.get(frame.f_code.co_filename, False)
        if path is False:
            path = files[frame.f_code.co_filename] = _package_file(frame.f_code.co_filename)
        if path is None:
            return None
        if path not in ran:
            up = frame.f_back
            while up is not None and not (up.f_code.co_name == "<module>" and up.f_code.co_filename not in outer):
                up = up.f_back
            if up is None:  # not run by an import
                ran.append(path)
        if frame.f_code.co_qualname == FIRST_STEP:
            f = frame
            while f is not None:
                p = _package_file(f.f_code.co_filename)
                if p is not None and f.f_code.co_filename != __file__:
                    stack.append((p, f.f_code.co_qualname))
                f = f.f_back
            raise Reached

    saved = sys.argv
    sys.argv = ["train/main.py", *argv]
    sys.settrace(tracer)
    try:
        entry.main()
    except Reached:
        pass
    finally:
        sys.settrace(None)
        sys.argv = saved
    return stack[::-1], ran


def main(argv: list[str] | None = None) -> int:
    from data.synthetic.__main__ import main as synthetic

    overrides = list(sys.argv[1:] if argv is None else argv)
    with tempfile.TemporaryDirectory() as tmp:
        synthetic(["--out", f"{tmp}/data", "--num-clips", "16", "--seed", "0"])
        path, ran = trace(["--config", str(ROOT / "configs" / "demo.yaml"), "train.max_steps=1",
                           f"train.output_dir={tmp}/run", f"data.shards={tmp}/data", *overrides])
    if not path:
        print("the run ended before its first step", file=sys.stderr)
        return 1
    files = list(dict.fromkeys(p for p, _ in path))
    print(f"control path from main() to the first step: {len(files)} files, {len(path)} calls")
    for p, function in path:
        print(f"  {p}  {function}")
    print(f"files whose functions ran before the first step (imports aside): {len(ran)}")
    print("  " + " ".join(ran))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
