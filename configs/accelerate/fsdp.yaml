# Fully sharded data parallel (FSDP2): parameters, gradients and optimizer state sharded per
# transformer block. For models that do not fit one GPU with DDP.
#   accelerate launch --config_file configs/accelerate/fsdp.yaml -m cli.main sft --model meta-llama/Llama-3.2-1B ...
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: bf16
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_cpu_ram_efficient_loading: true
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: SHARDED_STATE_DICT
rdzv_backend: static
same_network: true
