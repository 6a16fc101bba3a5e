# Fine-tune the released GeoWizard on your own folder with LoRA adapters (rank 16 on the attention projections;
# the frozen UNet needs no optimiser state and no EMA copy), for a single GPU.
#   geowizard train --config finetune_lora.yaml
# Relative paths are read from this file's folder.
preset: reference
init: geowizard
checkpoint: lemonaddie/geowizard
base: stabilityai/stable-diffusion-2
lora_rank: 16
learning_rate: 1.0e-4
mixed_precision: bf16
train_batch_size: 2
gradient_accumulation_steps: 16
max_train_steps: 2000
checkpointing_steps: 250
invalid_policy: mask          # real captures: score only measured pixels
datasets: [my_data]           # geowizard make-dataset-manifest my_data --domain indoor ...
validation_datasets: [my_val]
validation_steps: 250
output_dir: runs/my-lora
