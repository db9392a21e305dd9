# 8 GPUs on one node with DeepSpeed ZeRO-2 (optimizer state and gradients partitioned, bf16 compute with
# float32 masters). The trainer sees accelerate's DEEPSPEED state and builds the engine itself
# (core/distributed.py: init_deepspeed) around the conditioned model and its AdamW; the CLUB estimator
# keeps its own optimizer outside the engine. One optimizer step per micro-batch (train.grad_accum=1).
# Its checkpoints resume on the same number of GPUs; FSDP2 (fsdp.yaml) resumes on any.
#   accelerate launch --config_file launch/accelerate/deepspeed_zero2.yaml train/main.py --config configs/ph2d.yaml ...
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 1
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
rdzv_backend: static
same_network: true
use_cpu: false
