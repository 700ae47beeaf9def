"""nmr6d: Neural Mesh Refiner for monocular 6-DoF car pose refinement (Wu et al.).

Layers (a lower layer never imports a higher one):
``kernels`` (Warp only) -> ``nmr6d.geometry``, ``nmr6d.reference``, ``nmr6d.render`` (the Warp
front end and torch bridge) -> pipeline stages -> CLI and ``experiments/``.
"""

__version__ = "0.1.0"
