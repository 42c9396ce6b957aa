# DeepSpeed ZeRO-3: parameters sharded too; full 16-bit weights gathered at save so the output
# is a plain Hugging Face directory (needs `pip install deepspeed`).
#   accelerate launch --config_file configs/accelerate/deepspeed_zero3.yaml -m cli.main sft --config configs/sentiment/sft.yaml
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 3
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: true
  zero3_save_16bit_model: true
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: bf16
rdzv_backend: static
same_network: true
