# Fully sharded data parallel (FSDP2): parameters, gradients and optimizer state sharded over the GPUs, per
# transformer block, for models that do not fit one GPU with DDP. Every stage runs under it: the final model is
# gathered (every process) and saved as a plain HF directory; PPO/RLOO/GRPO sample with the policy gathered once
# per rollout (the reference and reward models are replicated). docs/distributed.md ("FSDP2") has the details.
#   accelerate launch --config_file configs/accelerate/fsdp.yaml -m cli.main sft --config configs/sentiment/sft.yaml --model meta-llama/Llama-3.2-1B --precision bf16
# Checkpoints are sharded (SHARDED_STATE_DICT, torch.distributed.checkpoint): --resume under FSDP.
# Not run on GPUs here; its code path is what fsdp_cpu.yaml (these settings on 2 CPU processes) runs in CI.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: 'no'   # precision comes from the stage config (--precision bf16)
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP   # the model's _no_split_modules (LlamaDecoderLayer, ...)
  # false: every process loads the weights itself. true would load them on rank 0 only and leave the OTHER
  # models a stage loads (DPO's reference, PPO's reference and reward model) on the meta device elsewhere.
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: SHARDED_STATE_DICT
rdzv_backend: static
same_network: true
