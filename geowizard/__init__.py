"""GeoWizard joint depth + normal diffusion predictor (Fu et al., ECCV 2024).

The pipeline lands with the predictor issue; this package is installed now so
that the toolkit's layout and packaging are in place.
"""
