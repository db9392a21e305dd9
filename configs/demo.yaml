# The embedded default: the tiny preset (real classes, seeded random weights) on synthetic shards, on CPU.
# `make demo` writes the shards first (python -m data.synthetic --out runs/demo-data ...).
model:
  preset: tiny
data:
  shards: runs/demo-data
  batch_size: 8
  num_frames: 17
  height: 64
  width: 64
optim:
  lr: 1.0e-3
  warmup_steps: 5
club:
  lr: 1.0e-3
  main_every: 10
train:
  name: demo
  max_steps: 40
  device: cpu
logging:
  every: 5
sampler:  # the export's inference defaults: the tiny random backbone gains nothing from guidance or 50 steps
  steps: 10
  guidance_scale: 1.0
