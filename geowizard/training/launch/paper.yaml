# Reproduce the paper's recipe (spec §4-§5): Adam at 1e-5, 20,000 steps of 256 samples, from Stable Diffusion 2.
# With 8gpu.yaml: 4 samples x 8 processes x 8 accumulation = 256. Relative paths are read from this file's folder.
preset: paper
base: stabilityai/stable-diffusion-2
image_encoder: lambdalabs/sd-image-variations-diffusers
datasets: [data/hypersim, data/replica, data/kenburns, data/objaverse]   # folders in the geowizard_dataset.json layout
validation_datasets: [data/val_indoor, data/val_object]
output_dir: runs/geowizard-paper
