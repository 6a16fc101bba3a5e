"""The command-line faces: ``recon-mesh`` (:mod:`recon.cli.recon_mesh`), its preview, and the helpers every tool shares.

``recon-cues``, ``recon-eval`` and ``recon-app`` live with their subsystems
(:mod:`recon.cues.cli`, :mod:`recon.evaluation.cli`, :mod:`recon.app.cli`) and
use :mod:`recon.cli.common` too.
"""
