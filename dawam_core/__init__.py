"""The bottom floor under ``bank``, ``pipeline`` and ``dawam``: what all three use.

SE(2) angles and poses (:mod:`dawam_core.se2`), quaternions through SciPy's ``Rotation``
(:mod:`dawam_core.rotation`), atomic file I/O, canonical JSON, hashes, output-directory locks and safe names
(:mod:`dawam_core.io`), manifests (:mod:`dawam_core.manifest`), typed configs with one override syntax
(:mod:`dawam_core.config`), console output (:mod:`dawam_core.console`) and the CLI runner that turns errors into one
line (:mod:`dawam_core.cli`). Nothing here imports the three packages above it.
"""
