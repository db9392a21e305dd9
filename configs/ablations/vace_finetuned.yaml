# Ablation (paper Sec. 4.4): without the whole dual objective, flow matching only ("VACE-Finetuned").
base: ../ph2d.yaml
loss:
  lambda_dis: 0.0
  lambda_task: 0.0
  lambda_emb: 0.0
train:
  name: ph2d-vace-finetuned
