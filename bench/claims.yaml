# The method's claims as `python -m bench.ablations --check` measures them: thresholds are data, not code.
#
# Each claim compares one cell of two objectives (bench/variants.yaml, bench/report.py COLUMNS) at one step count on every
# training seed: it holds on a seed when  cell(a) - cell(b) >= margin  (a negative margin bounds a cost). A claim
# holds when it holds on at least `share` of the seeds of each group that ran both variants at that step; the
# check exits 1 when any claim does not. Change a margin or a share only with the measurement that supports it,
# taken on tuning seeds (docs/evaluation.md, Claims).
claims:
  - name: L_disentangle takes the embodiment out of z_task sooner
    cell: embodiment_from_z_task
    step: 40
    a: no_disentangle
    b: full
    margin: 0.15
    share: 0.6
  - name: L_disentangle costs no task
    cell: task_from_z_task
    step: 200
    a: full
    b: no_disentangle
    margin: -0.10
    share: 1.0
  - name: the task contrast puts the task into z_task
    cell: task_from_z_task
    step: 200
    a: full
    b: no_contrast
    margin: 0.30
    share: 1.0
  - name: the contrastive losses make z_emb steer the agent
    cell: swap_in
    step: 200
    a: full
    b: vace_finetuned
    margin: 0.30
    share: 1.0
  # The paper's Table 2 (fixed before they were first measured on the pretrained backbone, 2026-12-17): the full
  # objective against VACE fine-tuned with flow matching alone, on the transfers' fidelity in the agent region
  # against the counterparts and on the transfer probe.
  - name: the full objective beats FM only on transfer fidelity in the agent region
    cell: transfer_agent_psnr
    step: 200
    a: full
    b: vace_finetuned
    margin: 0.0
    share: 0.6
  - name: the full objective beats FM only on the transfer probe
    cell: transfer_probe
    step: 200
    a: full
    b: vace_finetuned
    margin: 0.0
    share: 0.6
