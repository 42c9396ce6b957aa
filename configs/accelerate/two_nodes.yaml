# Two machines (nodes), data parallel: run `accelerate launch` once on EACH node with this file, changing only
# machine_rank (0 on the node whose address is main_process_ip, 1 on the other). num_processes is the TOTAL
# over the nodes (each node starts num_processes / num_machines: one per GPU). Every node needs the same code,
# configs and data paths, and the output directory on a filesystem both see (the main process writes the
# outputs; every process writes its RNG file into each checkpoint). docs/distributed.md has the SLURM recipe.
#   node 0: accelerate launch --config_file configs/accelerate/two_nodes.yaml --machine_rank 0 -m cli.main sft --config my.yaml
#   node 1: accelerate launch --config_file configs/accelerate/two_nodes.yaml --machine_rank 1 -m cli.main sft --config my.yaml
# tests/distributed/test_two_nodes.py runs it on one machine: 2 node groups of 1 CPU process, 127.0.0.1.
# For FSDP across nodes, add the fsdp_config of fsdp.yaml and distributed_type: FSDP.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU     # torchrun's launcher; on machines without GPUs the engine makes it a gloo group
num_machines: 2
machine_rank: 0                 # 0 on the main node, 1 on the other (or pass --machine_rank)
num_processes: 16               # total: 8 GPUs per node x 2 nodes
main_process_ip: 10.0.0.1       # the address of node 0, reachable from node 1
main_process_port: 29500
rdzv_backend: static            # fixed ranks from machine_rank; c10d for elastic (then all nodes use the same port)
same_network: true
gpu_ids: all
mixed_precision: 'no'           # precision comes from the stage config (--precision bf16)
debug: false
