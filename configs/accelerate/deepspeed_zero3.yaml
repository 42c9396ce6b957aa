# DeepSpeed ZeRO-3: parameters sharded too (needs `pip install -e .[deepspeed]`). SFT, reward and DPO (with
# save_models: false) are meant to run under it (SFT has run: 2 CPU processes, equal to one process); the full 16-bit weights are gathered at the end so the output is a plain
# Hugging Face directory. PPO, DPO's save_models and reward's gold_eval_data need the full weights on one
# process and stop with a one-line error: use deepspeed_zero2.yaml or ddp_multi_gpu.yaml for those.
#   accelerate launch --config_file configs/accelerate/deepspeed_zero3.yaml -m cli.main sft --config configs/sentiment/sft.yaml --precision bf16
# As for ZeRO-2: grad_accum_steps: 1, clipping by gradient_clipping, --resume on the same process count.
# zero3_init_flag is false: with it, transformers would partition EVERY model a stage loads at from_pretrained
# (DPO's frozen reference included), not only the one accelerate prepares.
# On CPU (--num_processes 2; rlhf's engine switches a CPU launch to DeepSpeed) tests/distributed/test_deepspeed.py
# runs it (slow: deepspeed JIT-compiles a communication op on its first run).
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 3
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
  zero3_save_16bit_model: true
num_processes: 8
num_machines: 1
machine_rank: 0
mixed_precision: 'no'   # precision comes from the stage config (--precision bf16)
rdzv_backend: static
same_network: true
