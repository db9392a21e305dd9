# GPU image for training on CUDA hosts (no Docker engine on the CPU dev/CI machine; see docs/training.md).
#   docker build -t xembody .
#   docker run --gpus all --ipc=host -v /models:/models -v /data:/data xembody \
#       --config_file launch/accelerate/single.yaml train/main.py --config configs/ph2d.yaml \
#       model.pretrained=/models/Wan2.1-VACE-1.3B-diffusers model.image_encoder=/models/clip data.shards=/data/ph2d
# Multi-node under SLURM, with the image on every node (e.g. through pyxis/enroot):
#   srun --container-image=xembody ... launch/slurm/node.sh --config configs/ph2d.yaml ...
# The base image brings CUDA PyTorch; everything else is installed at the versions the CPU CI tested
# (constraints.txt without its CPU torch pin). Another CUDA / PyTorch:
#   docker build --build-arg PYTORCH_VERSION=2.8.0 --build-arg CUDA_VERSION=12.6 -t xembody .
ARG PYTORCH_VERSION=2.9.1
ARG CUDA_VERSION=12.8
ARG CUDNN_VERSION=9
ARG BASE_IMAGE=pytorch/pytorch:${PYTORCH_VERSION}-cuda${CUDA_VERSION}-cudnn${CUDNN_VERSION}-runtime
FROM ${BASE_IMAGE}

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    DS_BUILD_OPS=0 \
    HF_HUB_OFFLINE=1

RUN apt-get update \
 && apt-get install -y --no-install-recommends git \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/xembody
COPY pyproject.toml constraints.txt README.md ./
COPY core ./core
COPY model ./model
COPY train ./train
COPY data ./data
COPY checkpoints ./checkpoints
COPY evaluation ./evaluation
COPY inference ./inference
COPY bench ./bench
COPY configs ./configs
COPY launch ./launch
RUN grep -v '^torch==' constraints.txt > /tmp/constraints-gpu.txt \
 && python -m pip install -c /tmp/constraints-gpu.txt . \
 && python -c "import torch, diffusers, accelerate, webdataset; print('torch', torch.__version__)"

ARG UID=1000
RUN useradd --create-home --uid ${UID} xembody && mkdir -p /opt/xembody/runs && chown xembody /opt/xembody/runs
USER xembody

# The documented entry point: accelerate launch train/main.py (the CMD below prints its options).
ENTRYPOINT ["accelerate", "launch"]
CMD ["--config_file", "launch/accelerate/single.yaml", "train/main.py", "--help"]
