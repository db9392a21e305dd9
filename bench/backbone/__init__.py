"""Pretrain the synthetic benchmark's backbone: a small Wan2.1-VACE that can draw the synthetic world.

    python -m bench.backbone --out DIR [--seed 0] [--held-out-embodiment gripper_black] [--threads 2]

The method freezes a pretrained VACE, and an edit shows only through a backbone that can draw the world it edits.
This command pretrains one with the real classes, as Wan and VACE are trained, at the `synthetic` preset's
dimensions (model/presets.py), in three parts:

1. the VAE (`vae.py`): `AutoencoderKLWan` on crops, frames and clips of the synthetic world, the agent's pixels
   weighted, then its decoder alone; its latents' statistics written into its config;
2. the transformer (`dit.py`): `WanVACETransformer3DModel` with Wan's flow matching on VACE contexts (the agent's
   mask, its box or a random box greyed out) encoded by that VAE, one embodiment never among its training clips;
3. the report (`report.py`): the agent's footprint, the VAE round trip and the backbone's masked redraw on held-out
   clips of another data seed, through the package's own loading path and sampler.

The text and image encoders are the tiny preset's (frozen, seeded random), as UMT5 and CLIP stay frozen in the
paper. The VAE, a codec of the world's pixels like Wan's, sees every embodiment's frames.

Each part is keyed by what it consumed (bench/keys.py: its settings, the normalised source of the code it runs,
the library versions, and the key of the part before it): a rerun into the same DIR reuses a part whose key is
unchanged (a changed report retrains nothing; a changed transformer setting keeps the VAE), and a stopped part
goes on from the state its stages save every `--save-every` steps under DIR/work/ (each step's batch and noise
come from (seed, stage, step), so the result is the uninterrupted run's).

DIR is written in the published diffusers layout (model_index.json, transformer/, vae/, text_encoder/,
tokenizer/, scheduler/; the CLIP as image_encoder/ + image_processor/, as Wan2.1-I2V-14B-480P-Diffusers has it) and
loads like the real weights:

    model.preset=synthetic model.pretrained=DIR model.image_encoder=DIR/image_encoder

DIR/report.json and DIR/README.md give the figures, the keys and the digest of the weights (what a benchmark cell
records as the backbone it ran on). The package is kept import-free so that each part's key covers its own code.
"""
