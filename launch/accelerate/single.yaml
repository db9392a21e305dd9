# One process on one device (a GPU when visible, else the CPU):
#   accelerate launch --config_file launch/accelerate/single.yaml train/main.py --config configs/demo.yaml
# bf16 is chosen by the run config (model.backbone_dtype), not here.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
mixed_precision: 'no'
use_cpu: false
