"""What can be checked here of the install path, CI entry and Dockerfile (no Docker engine on this machine)."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _requirement_name(spec: str) -> str:
    return re.split(r"[<>=!~\[; ]", spec, maxsplit=1)[0].lower().replace("_", "-")


def test_constraints_pin_cpu_torch_and_every_direct_dependency():
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[name.lower().replace("_", "-")] = version
    assert pins["torch"] == "2.13.0"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    for spec in project["dependencies"] + extras["dev"] + extras["lerobot"]:
        assert _requirement_name(spec) in pins, f"{spec} is not pinned in constraints.txt"
    required = {_requirement_name(s) for s in project["dependencies"]}
    assert {"torch", "accelerate", "deepspeed", "webdataset", "wandb", "opencv-python-headless", "diffusers",
            "transformers", "safetensors"} <= required


def test_pyproject_torch_range_admits_gpu_builds():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    torch_spec = next(s for s in project["dependencies"] if _requirement_name(s) == "torch")
    assert "==" not in torch_spec  # GPU users keep their CUDA build


def test_readme_quick_start_is_make_demo_and_make_test():
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    commands = [line.split("#")[0].strip() for line in quick.splitlines() if line.startswith("    make")]
    assert commands == ["make demo", "make test"]
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^demo:", makefile, re.M) and re.search(r"^test:", makefile, re.M)
    assert "-c constraints.txt" in makefile


def test_ci_calls_make_test():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci and ci.startswith("#!/usr/bin/env bash")


def test_make_test_lints_first_and_the_lint_refuses_a_line_over_120_columns_or_an_unused_import(tmp_path):
    recipe = (ROOT / "Makefile").read_text().split("\ntest:", 1)[1].split("\n\n", 1)[0]
    assert recipe.index("-m ruff check .") < recipe.index("-m pytest")
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())  # the repository's [tool.ruff]
    (tmp_path / "ok.py").write_text(f"X = {'1' * 116}\n")  # 120 columns
    (tmp_path / "bad.py").write_text(f"import os\n\nX = {'1' * 117}\n")
    done = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", "."],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1, done.stdout + done.stderr
    found = sorted(line.split(" ", 2)[:2] for line in done.stdout.splitlines() if line.startswith("bad.py:"))
    assert found == [["bad.py:1:8:", "F401"], ["bad.py:3:121:", "E501"]], done.stdout
    assert "ok.py" not in done.stdout


def test_dockerfile_copies_what_exists_and_runs_the_entry_point():
    lines = (ROOT / "Dockerfile").read_text().splitlines()
    copies = [shlex.split(line)[1:-1] for line in lines if line.startswith("COPY ")]
    assert copies
    for sources in copies:
        for source in sources:
            assert (ROOT / source).exists(), f"Dockerfile copies {source}, which is not in the repository"
    text = "\n".join(lines)
    assert re.search(r"^FROM \$\{BASE_IMAGE\}", text, re.M) and "ARG BASE_IMAGE=pytorch/pytorch:" in text
    assert re.search(r"^USER (?!root)", text, re.M)
    assert "grep -v '^torch==' constraints.txt" in text  # pinned, but the base image's CUDA torch stays
    cmd = next(line for line in lines if line.startswith("CMD "))
    for path in re.findall(r'"([\w/.-]+\.(?:py|yaml))"', cmd):
        assert (ROOT / path).is_file(), path
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignored and "runs" in ignored


def test_dockerfile_installs_every_package_and_a_torch_within_range():
    text = (ROOT / "Dockerfile").read_text()
    copied = {src for line in text.splitlines() if line.startswith("COPY ") for src in shlex.split(line)[1:-1]}
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    for pattern in packages:
        assert pattern.rstrip("*") in copied, f"pyproject packages {pattern}, but the Dockerfile does not copy it"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert {"pyproject.toml", "constraints.txt", project["readme"]} <= copied  # what `pip install .` reads
    assert {"configs", "launch"} <= copied  # what the entry point and the SLURM scripts read
    # The base image's PyTorch (a build argument) must satisfy pyproject's range.
    version = re.search(r"^ARG PYTORCH_VERSION=([\d.]+)$", text, re.M).group(1)
    torch_spec = next(s for s in project["dependencies"] if _requirement_name(s) == "torch")
    for op, bound in re.findall(r"(>=|<=|<|>|==)\s*([\d.]+)", torch_spec):
        v, b = tuple(map(int, version.split("."))), tuple(map(int, bound.split(".")))
        assert {"<": v < b, "<=": v <= b, ">": v > b, ">=": v >= b, "==": v == b}[op], (version, torch_spec)
    assert "${PYTORCH_VERSION}-cuda${CUDA_VERSION}" in text
    assert re.search(r'^ENTRYPOINT \["accelerate", "launch"\]', text, re.M) and '"train/main.py"' in text


def _pins(path: Path) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, _, version = line.partition("==")
            pins[_requirement_name(name)] = version
    return pins


def test_pyproject_ranges_admit_the_gpu_image_and_the_carried_wheels():
    """The GPU hosts' versions (bench/gpu_image.txt) and the wheels the device check carries there
    (bench/device_wheels.sh) satisfy pyproject's ranges, and Python 3.12 its requires-python."""
    from packaging.specifiers import SpecifierSet
    from packaging.version import Version

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert Version("3.12") in SpecifierSet(project["requires-python"])
    image = _pins(ROOT / "bench" / "gpu_image.txt")
    assert image["torch"] == "2.11.0" and image["transformers"] == "5.17.0" and image["accelerate"] == "1.15.0"
    wheels_sh = (ROOT / "bench" / "device_wheels.sh").read_text()
    listed = wheels_sh.split("WHEELS=(", 1)[1].split(")", 1)[0]
    carried = {_requirement_name(n): v for n, _, v in (w.partition("==") for w in listed.split())}
    assert not image.keys() & carried.keys()  # one version of each: the image's or a carried one
    checked = 0
    for spec in project["dependencies"]:
        name = _requirement_name(spec)
        version = image.get(name) or carried.get(name)
        if version is None:  # not on the image and not needed by the check (wandb, deepspeed)
            continue
        assert Version(version) in SpecifierSet(spec[len(name):].split(";")[0]), f"{spec} excludes {name} {version}"
        checked += 1
    assert checked >= 15
