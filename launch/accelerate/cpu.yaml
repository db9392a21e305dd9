# Two processes on the CPU over gloo, running the same FSDP2 code as the GPUs (tests, debugging):
#   accelerate launch --config_file launch/accelerate/cpu.yaml train/main.py --config configs/demo.yaml
# (`accelerate launch --cpu --num_processes 2` would start one process: accelerate's --cpu path uses its
# simple launcher. MULTI_GPU with use_cpu starts two through torchrun, and they join a gloo group.)
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'
rdzv_backend: static
same_network: true
use_cpu: true
