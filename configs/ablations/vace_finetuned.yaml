# Ablation (paper Sec. 4.4): without the whole dual objective, flow matching only ("VACE-Finetuned").
# The variant `vace_finetuned` of bench/variants.yaml: its settings are this file's, less `base` and `train.name`.
base: ../ph2d.yaml
loss:
  lambda_dis: 0.0
  lambda_task: 0.0
  lambda_emb: 0.0
train:
  name: ph2d-vace-finetuned
