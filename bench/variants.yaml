# The objectives `python -m bench.ablations` trains, one entry a variant, and the defaults of the objective that
# depart from the paper: the one source of both (bench/variants.py reads it; docs/benchmarks.md links here).
#
# A variant: `slug` (its name on the command line and in the cells), `label` (its row in the tables), its settings
# on top of configs/demo.yaml: `config` (a config file whose keys, less `base` and `train.name`, are its settings:
# the paper's ablations are configs users train on PH2D, configs/ablations/) or `set` (dot-list overrides), and
# `trains` (false: nothing is trained; its export is the freshly built model, closed injection: VACE itself).
variants:
  - slug: full
    label: full objective
    set: []
  - slug: no_disentangle
    label: w/o L_disentangle
    config: configs/ablations/no_disentangle.yaml
  - slug: no_contrast
    label: w/o L_contrast
    config: configs/ablations/no_contrast.yaml
  - slug: vace_finetuned
    label: VACE-finetuned (FM only)
    config: configs/ablations/vace_finetuned.yaml
  # The paper's VACE baseline: the backbone alone, each swap's target image as VACE's reference image, rendered
  # and measured on the same swaps, seeds and counterparts as the trained variants (evaluate --vace-baseline).
  - slug: vace_reference
    label: VACE + reference image (no training)
    set: []
    trains: false
  # The form of L_disentangle the null margin replaced (results/null-margin-tuning-backbone-v3-cpu2-2026-12-18-4af2e1d.md).
  - slug: constant_margin
    label: full, constant margin 0.2
    set: [club.null_margin=false]
# The paper's ablations (Sec. 4.4) and its baseline: the default --variants.
ablations: [full, no_disentangle, no_contrast, vace_finetuned, vace_reference]
# Every default of the objective that departs from the paper: each is the variant `paper_<name>`, the full objective
# with that departure switched back to the paper's form (`set`) and every other default kept; `paper_form` switches
# back all of them at once. The report's departures table gives, per departure, paper form minus default on each
# seed group. docs/configuration.md lists the same keys.
departures:
  - name: estimator_steps
    paper: one estimator step per training step (alternating)
    default: club.estimator_steps=10 on the step's own embeddings
    set: [club.estimator_steps=1]
  - name: standardize
    paper: the estimator on raw embeddings
    default: club.standardize=true (batch-standardised z_task, L2-normalised z_emb)
    set: [club.standardize=false]
  - name: hinge
    paper: the bound itself
    default: club.hinge=true past the bound's null at each batch (club.null_margin=true; a bound within it left alone)
    set: [club.hinge=false]
  - name: contrast
    paper: Eq. 2, InfoNCE over cosine similarity, one positive against the other classes
    default: SupCon's L_out, temperature 0.1, every same-class sample a positive
    set: [loss.contrast=infonce, loss.temperature=1.0]
  - name: gate_rate
    paper: one learning rate for every trained weight
    default: the injection gates at 100x optim.lr without weight decay
    set: [optim.groups.gate.lr_scale=1, optim.groups.gate.weight_decay=0.01]  # optim.weight_decay's default
