# 8 GPUs on one node, FSDP2 applied by the trainer's own parallelize function (core/distributed.py:
# fully_shard per adapter block, bf16 compute, fp32 master weights, reduce and optimizer state; the frozen
# backbone replicated in bf16). accelerate only launches the processes and owns the NCCL process group,
# so its distributed_type is MULTI_GPU: its own FSDP plugin would take one model and pair optimizer i
# with model i, which the second (CLUB) optimizer breaks.
#   accelerate launch --config_file launch/accelerate/fsdp.yaml train/main.py --config configs/ph2d.yaml ...
# Multi-node: set num_machines, machine_rank, main_process_ip/port (the SLURM scripts do).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'
rdzv_backend: static
same_network: true
use_cpu: false
