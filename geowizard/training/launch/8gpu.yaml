# accelerate config: 8 processes on the 8 GPUs of one machine (the reference's node_config/8gpu.yaml).
#   accelerate launch --config_file 8gpu.yaml -m geowizard train --config run.yaml
# With the reference preset (4 samples x 8 accumulation per process) the global batch is the paper's 256.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
machine_rank: 0
gpu_ids: all
mixed_precision: 'no'
downcast_bf16: 'no'
main_training_function: main
same_network: true
rdzv_backend: static
use_cpu: false
