"""Training and fine-tuning GeoWizard (``../shared/specs/geowizard-training.md``).

* :mod:`~geowizard.training.config`: :class:`TrainConfig`, its presets and YAML run files;
* :mod:`~geowizard.training.model`: the UNet to train, from Stable Diffusion 2 or a released checkpoint, and LoRA;
* :mod:`~geowizard.training.noise`, :mod:`~geowizard.training.objective`: pyramid noise and the v-prediction loss;
* :mod:`~geowizard.training.step`: encoding a micro-batch and one forward/backward pass;
* :mod:`~geowizard.training.trainer`: the loop on one process or many (accelerate), with resume;
* :mod:`~geowizard.training.checkpoint`, :mod:`~geowizard.training.export`: checkpoints and the released layout;
* :mod:`~geowizard.training.validate`: validation during training;
* :mod:`~geowizard.training.data`: samples in the toolkit's conventions, transforms, the generic folder layout,
  Hypersim and G-Objaverse adapters, and the dataset mixture.

The class labels of a mixed-domain batch are :func:`geowizard.conditioning.batch_class_labels`.
Nothing here imports the reconstruction chain; accelerate configs and example run files are in ``launch/``.
"""
