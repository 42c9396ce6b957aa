# FSDP2 on 2 CPU processes (gloo), no GPU: parameters, gradients and optimizer state sharded per transformer
# block, exactly as fsdp.yaml does on GPUs. The FSDP tests (tests/distributed/test_fsdp.py) and the CPU scaling
# benchmark run it; every stage (sft, reward, dpo, ppo/rloo/grpo, pipeline) runs under it.
#   accelerate launch --config_file configs/accelerate/fsdp_cpu.yaml -m cli.main sft --config configs/sentiment/sft.yaml
#
# accelerate 1.16 enables FSDP only for accelerator process groups; on a machine without one it would keep
# these settings and silently run plain data parallelism. rlhf's engine switches such a launch to accelerate's
# FSDP code path (torch's fully_shard runs on a CPU device mesh with gloo), so the checkpoints are sharded and
# summary.json / trainer_state.json say DistributedType.FSDP. Only FSDP2 (fsdp_version: 2) is supported on CPU.
# Several runs on one machine need different ports: --main_process_port N.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_processes: 2
num_machines: 1
machine_rank: 0
mixed_precision: 'no'   # precision comes from the stage config (--precision bf16), not from here
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP   # one FSDP unit per decoder block (the model's _no_split_modules)
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: SHARDED_STATE_DICT        # checkpoints: torch.distributed.checkpoint shards per process
rdzv_backend: static
same_network: true
