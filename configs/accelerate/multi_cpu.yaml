# 2 CPU processes on one machine (gloo). Used by the distributed tests and the CPU scaling check.
#   accelerate launch --config_file configs/accelerate/multi_cpu.yaml -m cli.main sft --config configs/sentiment/sft.yaml
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
num_processes: 2
num_machines: 1
machine_rank: 0
mixed_precision: 'no'
use_cpu: true
rdzv_backend: static
same_network: true
debug: false
