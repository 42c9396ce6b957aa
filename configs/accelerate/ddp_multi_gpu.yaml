# Data parallel (DDP, NCCL) on the GPUs of one machine: one process per GPU, each with a full model copy;
# gradients all-reduced every optimizer step. Every stage (sft, reward, dpo, ppo, pipeline) runs under it.
#   accelerate launch --config_file configs/accelerate/ddp_multi_gpu.yaml -m cli.main dpo --config configs/sentiment/dpo.yaml --precision bf16
#   rlhf dpo --config configs/sentiment/dpo.yaml --precision bf16 --accelerate_config configs/accelerate/ddp_multi_gpu.yaml
# batch_size in the stage config is PER PROCESS: the global batch is batch_size x grad_accum_steps x num_processes.
# Precision comes from the stage config (--precision bf16: bf16 autocast, fp32 weights), not from this file.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_processes: 8        # one per GPU (or pass --num_processes N to accelerate launch)
num_machines: 1
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'   # see --precision above
rdzv_backend: static
same_network: true
debug: false
