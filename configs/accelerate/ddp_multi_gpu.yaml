# Data-parallel (DDP) on every GPU of one machine; bf16 autocast.
#   accelerate launch --config_file configs/accelerate/ddp_multi_gpu.yaml -m cli.main dpo --config configs/sentiment/dpo.yaml --precision bf16
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_processes: 8        # one per GPU
num_machines: 1
machine_rank: 0
gpu_ids: all
mixed_precision: bf16
rdzv_backend: static
same_network: true
debug: false
