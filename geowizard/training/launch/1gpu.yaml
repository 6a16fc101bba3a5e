# accelerate config: one process on one GPU (the reference's node_config/1gpu.yaml).
#   accelerate launch --config_file 1gpu.yaml -m geowizard train --config run.yaml
# The global batch is train_batch_size x gradient_accumulation_steps x num_processes: with the reference's
# 4 x 8 it is 32 here; set gradient_accumulation_steps: 64 in the run file for the paper's 256.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
machine_rank: 0
gpu_ids: '0'
mixed_precision: 'no'   # the run file's mixed_precision decides (fp32 like the reference, or bf16)
downcast_bf16: 'no'
main_training_function: main
same_network: true
rdzv_backend: static
use_cpu: false
