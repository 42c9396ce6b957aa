# DeepSpeed ZeRO-2: optimizer state and gradients sharded over the GPUs, parameters replicated (needs
# `pip install -e .[deepspeed]`, not a dependency of rlhf). Meant for every stage, PPO included (SFT is what has run:
# on 2 CPU processes, equal to one process).
#   accelerate launch --config_file configs/accelerate/deepspeed_zero2.yaml -m cli.main dpo --config configs/sentiment/dpo.yaml --precision bf16
# Under DeepSpeed the engine steps inside accelerator.backward: use grad_accum_steps: 1 (rlhf refuses more;
# raise batch_size instead), and gradient clipping is DeepSpeed's gradient_clipping below (max_grad_norm is
# not applied). Checkpoints are partitioned per process: --resume on the same number of processes.
# On CPU (--num_processes 2; rlhf's engine switches a CPU launch to DeepSpeed) tests/distributed/test_deepspeed.py
# runs it (slow: deepspeed JIT-compiles a communication op on its first run).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: 'no'   # precision comes from the stage config (--precision bf16)
rdzv_backend: static
same_network: true
