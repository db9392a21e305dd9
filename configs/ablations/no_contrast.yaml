# Ablation (paper Sec. 4.4): without the intra-space contrastive losses L_task_contrast and L_emb_contrast.
# The variant `no_contrast` of bench/variants.yaml: its settings are this file's, less `base` and `train.name`.
base: ../ph2d.yaml
loss:
  lambda_task: 0.0
  lambda_emb: 0.0
train:
  name: ph2d-no-contrast
