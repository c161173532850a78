"""cpd_viewer: rail fastener tightness from 3D scans with the CPD method.

The compute core (``cpd_viewer.core``, ``cpd_viewer.pipeline``) imports numpy, scipy and open3d
only; torch lives in ``cpd_viewer.model``; viser in ``cpd_viewer.gui``.
"""

__version__ = "0.1.0"
