#!/usr/bin/env bash
# Run HERE (a machine with PyPI), before a device check: downloads into .whl/ exactly the wheels that the GPU
# hosts' image lacks and bench/device_check.sh needs, for CPython 3.12 on manylinux x86_64 (or pure Python),
# one version each, and prints their total size (the working tree that travels, .whl/ included, is 64 MiB).
#   bash bench/device_wheels.sh          then: run(command="bash bench/device_check.sh", carry=[".whl"])
#
# The list was resolved once with dependencies against the image (REFERENCES.md "The GPU hosts the benchmark
# runs on"; the device tool's KINDS.md package list): `pip install --dry-run --report` of the five top-level
# packages in the Python 3.12 venv of `make rehearse-device` (the image's versions) names what it would add.
# Of that, imageio-ffmpeg (68 MB, a bundled ffmpeg) is left out: DiffSynth-Studio needs it only to read and
# write video files, which the side by side does not do; everything else is imported on the check's paths.
#   ours:            diffusers (+ importlib_metadata, lazy-importer), webdataset, braceexpand, ftfy (+ wcwidth)
#   side by side:    diffsynth (+ modelscope, imported at `import diffsynth`; modelscope-hub; cryptography,
#                    cffi, pycparser for modelscope-hub)
# The image already has: torch, torchvision, torchaudio, transformers, accelerate, safetensors, numpy,
# huggingface_hub, peft, pandas, einops, imageio, regex, requests, filelock, pillow, pyyaml, tqdm, zipp, ...
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
WHEELS=(
    diffusers==0.43.0 importlib_metadata==10.2.0 lazy-importer==0.1.0
    webdataset==1.0.2 braceexpand==0.1.7 ftfy==6.3.1 wcwidth==0.9.6
    diffsynth==2.1.12 modelscope==1.40.2 modelscope-hub==0.5.1 cryptography==51.0.1 cffi==2.1.1 pycparser==3.12
)
LIMIT_MIB=${LIMIT_MIB:-40}  # of the tree's 64 MiB: the rest is the repository itself (and shared/)

rm -rf .whl && mkdir -p .whl
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl "${WHEELS[@]}"

# One version of each (two stop the offline install), and every one of the list there.
names=$(for f in .whl/*.whl; do basename "$f" | cut -d- -f1 | tr 'A-Z_.' 'a-z--'; done | sort)
if [ -n "$(echo "$names" | uniq -d)" ]; then echo "two versions of: $(echo "$names" | uniq -d)" >&2; exit 1; fi
if [ "$(echo "$names" | wc -l)" -ne "${#WHEELS[@]}" ]; then echo "expected ${#WHEELS[@]} wheels, got: $names" >&2; exit 1; fi

# The commit the check runs (the device machine gets the working tree without .git).
{ git rev-parse --short HEAD 2>/dev/null || echo unknown; } > .whl/COMMIT
[ -z "$(git status --porcelain --untracked-files=no 2>/dev/null)" ] || echo "(with uncommitted changes)" >> .whl/COMMIT

ls -l .whl/*.whl | awk '{printf "%9.2f MiB  %s\n", $5 / 1048576, $9}'
total=$(du -cb .whl/*.whl | tail -1 | cut -f1)
echo "wheels: ${#WHEELS[@]} files, $(awk -v t="$total" 'BEGIN { printf "%.1f", t / 1048576 }') MiB in all" \
    "(limit here $LIMIT_MIB MiB), commit $(head -1 .whl/COMMIT)"
if [ "$total" -gt $((LIMIT_MIB * 1048576)) ]; then echo "over ${LIMIT_MIB} MiB" >&2; exit 1; fi
