# accelerate config: 2 machines x 8 GPUs = 16 processes. Run the same command on both machines, with
# machine_rank 0 on the first (whose address is main_process_ip) and 1 on the second:
#   accelerate launch --config_file 2nodes.yaml --machine_rank 0 -m geowizard train --config run.yaml
#   accelerate launch --config_file 2nodes.yaml --machine_rank 1 -m geowizard train --config run.yaml
# With 16 processes, gradient_accumulation_steps: 4 keeps the paper's global batch of 256 (4 x 16 x 4), and a
# run started on 8 GPUs with 8 accumulation steps resumes here on the same samples.
# Both machines must see the run file, the datasets and the output folder at the same paths (shared storage).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
num_processes: 16
machine_rank: 0
main_process_ip: 10.0.0.1
main_process_port: 29500
gpu_ids: all
mixed_precision: 'no'
downcast_bf16: 'no'
main_training_function: main
same_network: true
rdzv_backend: static
use_cpu: false
