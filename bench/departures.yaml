# Every default of the objective that departs from the paper, as `python -m bench.ablations` measures it: each is
# a variant of its own, `paper_<name>` = the full objective with that departure switched back to the paper's form
# (`set`) and every other default kept; `paper_form` switches back all of them at once. The report's departures
# table gives, per departure, paper form minus default on each seed group (docs/evaluation.md, Departures).
# docs/configuration.md lists the same keys; tests/test_bench_ablations.py checks that each `set` is a valid config.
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
