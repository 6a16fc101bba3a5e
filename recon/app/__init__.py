"""``recon-app``: a local web page (Gradio) to reconstruct a photo, inspect the mesh and the cues, and download them.

The page runs the same functions as ``recon-mesh`` (:mod:`recon.app.job`),
one request at a time in a worker process with a time limit
(:mod:`recon.app.pool`); :mod:`recon.app.page` lays the page out and
:mod:`recon.app.cli` starts the server. Install with
``pip install "geowizard-recon[app]"``.
"""
