# Ablation (paper Sec. 4.4): without L_disentangle. The CLUB estimator still trains (its bound is logged).
# The variant `no_disentangle` of bench/variants.yaml: its settings are this file's, less `base` and `train.name`.
base: ../ph2d.yaml
loss:
  lambda_dis: 0.0
train:
  name: ph2d-no-disentangle
