# Reproduce the paper's recipe (spec §4-§5): Adam at 1e-5, 20,000 steps of 256 samples, from Stable Diffusion 2.
# With 8gpu.yaml: 4 samples x 8 processes x 8 accumulation = 256. Relative paths are read from this file's folder.
preset: paper
base: stabilityai/stable-diffusion-2
image_encoder: lambdalabs/sd-image-variations-diffusers
datasets:
  - {type: hypersim, path: data/hypersim, camera_parameters: data/hypersim/metadata_camera_parameters.csv,
     split_file: data/hypersim/metadata_images_split_scene_v1.csv, split: train}
  - data/replica        # converted to the geowizard_dataset.json folder layout
  - data/kenburns       # likewise
  - {type: gobjaverse, path: data/gobjaverse, views: ["00000", "00010", "00020", "00030"]}
validation_datasets: [data/val_indoor, data/val_object]
output_dir: runs/geowizard-paper
