# Fully sharded data parallel (FSDP2): parameters, gradients and optimizer state sharded over the GPUs, per
# transformer block, for models that do not fit one GPU with DDP. SFT, reward and DPO (with save_models:
# false) run under it; the final model is gathered (accelerator.get_state_dict) and saved as a plain HF
# directory. PPO, DPO's save_models and reward's gold_eval_data need the full weights on one process and
# stop with a one-line error: use ddp_multi_gpu.yaml for those (docs/distributed.md).
#   accelerate launch --config_file configs/accelerate/fsdp.yaml -m cli.main sft --config configs/sentiment/sft.yaml --model meta-llama/Llama-3.2-1B --precision bf16
# Checkpoints are sharded (SHARDED_STATE_DICT, torch.distributed.checkpoint): --resume on the same number
# of processes. Not exercised by the CPU test suite (it needs GPUs).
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
