# 2 CPU processes on one machine without GPUs (gloo): the distributed tests and the CPU scaling check.
#   accelerate launch --config_file configs/accelerate/multi_cpu.yaml -m cli.main sft --config configs/sentiment/sft.yaml
#   rlhf sft --config configs/sentiment/sft.yaml --accelerate_config configs/accelerate/multi_cpu.yaml
#
# Why MULTI_GPU and not MULTI_CPU: accelerate 1.16 starts several CPU processes for MULTI_CPU only through
# mpirun (mpirun_config.mpirun_hostfile, Intel MPI/oneCCL); with MULTI_CPU and no hostfile, like with
# `--cpu --num_processes 2`, it silently starts ONE process. MULTI_GPU is its torchrun launcher, which starts
# num_processes workers whatever the hardware; on a machine without an accelerator rlhf's engine builds its
# Accelerator with cpu=True, so the workers form a gloo MULTI_CPU group (summary.json: num_processes 2).
# On a machine WITH GPUs this file runs DDP on the first num_processes GPUs (see ddp_multi_gpu.yaml).
# Two processes on the same port collide: pass --main_process_port N to `accelerate launch` (or add
# main_process_port here) when several runs share the machine.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_processes: 2
num_machines: 1
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'        # rlhf takes precision from the stage config (--precision bf16), not from here
use_cpu: true
rdzv_backend: static
same_network: true
debug: false
