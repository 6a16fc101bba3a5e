"""Training and fine-tuning GeoWizard (``../shared/specs/geowizard-training.md``): the pieces built so far.

* :mod:`geowizard.training.config`: :class:`TrainConfig`, its presets and YAML files;
* :mod:`geowizard.training.model`: the UNet to train, from Stable Diffusion 2 or a released checkpoint;
* :mod:`geowizard.training.noise`: the pyramid noise of the reference trainer, with explicit generators;
* :mod:`geowizard.training.objective`: the v-prediction target and the loss of one micro-batch.

The class labels of a mixed-domain batch are :func:`geowizard.conditioning.batch_class_labels`.
Nothing here imports the reconstruction chain.
"""
