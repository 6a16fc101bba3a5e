"""The numerical core: arrays in, arrays out.

Camera models, normal conventions, the depth-to-normal fitter, the shift/scale
(and focal) fit, BiNI and the depth fusion, grid meshes, metrics, shape checks
and the plausibility rules. Nothing here reads or writes a file, parses a
command line or loads the predictor; every function takes and returns arrays
in the toolkit's conventions (see :mod:`recon`).
"""
