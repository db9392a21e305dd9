# The paper's training run (Sec. 4.1): Wan2.1-VACE-1.3B frozen, task/embodiment encoders (64-d, one
# self-attention layer) and the 15-block adapter trained with FM + 1.0 L_dis + 0.5 L_task + 0.5 L_emb;
# AdamW 1e-5, CLUB estimator AdamW 1e-4, L_dis reaches the main model every 10 steps; 81 frames at
# 15 fps; global batch 40 on 8 GPUs (5 clips per GPU), two epochs.
#
# From the raw dataset, in order (docs/data.md, "From raw episodes to training shards"):
#
#   1. python -m data.catalogue --photos /data/ph2d-photos --out /data/ph2d-catalogue.yaml
#        photos/<embodiment>/*.jpg -> a catalogue: several images of each end effector (human_zed, h1_inspire,
#        ...), which is what embodiment.png (what z_emb sees) should show, not the scene
#   2. torchrun --nproc-per-node 8 -m data.prepare ph2d --raw /data/PH2D --out /data/ph2d-prepared \
#        --catalogue /data/ph2d-catalogue.yaml --height 480 'camera.intrinsics=[[...],[...],[...]]' \
#        detection.model=... tracking.model=... depth.model=...
#        -> ingest/ (15 fps clips, all-ones masks, no objects), trajectories/ (tracked agent masks, object
#        trajectories, catalogue images: the training shards), prepare-report.json
#   3. accelerate launch --config_file launch/accelerate/fsdp.yaml train/main.py --config configs/ph2d.yaml \
#        model.pretrained=/models/Wan2.1-VACE-1.3B-diffusers model.image_encoder=/models/clip-vit-h-14 \
#        data.shards=/data/ph2d-prepared/trajectories
#
# The trainer refuses data.ingest's output (all-ones masks, no objects) and one image per embodiment in one line
# naming the fix; data.allow_departures names a departure to train on it anyway. `python -m data.inspect DIR`
# reports the provenance of a shard set per embodiment.
#
# model.image_encoder: a CLIPVisionModel directory, e.g. the image_encoder/ of Wan2.1-I2V-14B-480P-Diffusers
# (ViT-H/14, 1280 wide). train.max_steps is two epochs: 2 * clips / 40; set it for your shard set.
model:
  preset: wan2.1-vace-1.3b
  pretrained: null  # required: the diffusers Wan2.1-VACE-1.3B directory
  image_encoder: null  # required: a CLIPVisionModel directory
  embed_dim: 64
  encoder_heads: 4
  num_cond_tokens: 4
  vace_scale: 1.0
  max_text_len: 512
  backbone_dtype: bfloat16
  activation_checkpointing: full
data:
  shards: null  # required: PH2D shards written by the ingest
  batch_size: 5  # per GPU; 8 GPUs -> global batch 40
  num_frames: 81
  height: 480
  width: 832
  fps: 15.0
  num_workers: 6  # raw clips decode at ~5/s per core at this size; precomputed shards need fewer
  chunk_size: 64
  max_bad_fraction: 0.01
loss:
  lambda_dis: 1.0
  lambda_task: 0.5
  lambda_emb: 0.5
  temperature: 0.1
  sigma_shift: 5.0
club:
  lr: 1.0e-4
  main_every: 10
  # L_disentangle leaves a bound within its null alone: the margin is the bound's 95th percentile over shufflings
  # of the gathered batch's pairs (club.null_margin, the default), so it follows the global batch. The paper's
  # bound: hinge: false; a constant margin instead: null_margin: false, margin: M.
optim:
  lr: 1.0e-5
  weight_decay: 0.01
  schedule: constant
  grad_clip: 1.0
  # The injection gates train at 100x optim.lr without decay (their group default): at 1e-5 a gate at the one
  # rate can reach at most 0.1 in 10,000 steps (results/conditioning-strength-cpu2-2026-12-16-a095093.md). The paper's single rate:
  #   groups: {gate: {lr_scale: 1.0, weight_decay: 0.01}}
train:
  name: ph2d
  max_steps: 10000
  device: cuda
logging:
  every: 10
  wandb:
    mode: online
    project: xembody
    tags: [ph2d]
