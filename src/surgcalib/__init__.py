"""surgcalib: markerless hand-eye calibration of the da Vinci surgical robot (dVRK).

Subpackages, one concept each (see docs/architecture.md):

- ``geometry``   SE(3)/SO(3), pinhole + OpenCV distortion, triangulation, line intersection, Kabsch.
- ``kinematics`` modified-DH chains, dVRK PSM + LND constants and JSON loader, LND keypoints.
- ``render``     differentiable Gaussian rasterizer (torch reference, numba CPU, gsplat CUDA).
- ``instrument`` articulated Gaussian model of the instrument (parts, PLY I/O, appearance fit).
- ``data``       SurgPose loader and the digital twin that writes SurgPose-format recordings.
- ``perception`` masks and keypoints from images (built-in network, SAM 2 adapter).
- ``calib``      the SurgCalib pipeline: EPnP init, RCM, two-phase render-and-compare, Kabsch.
- ``eval``       the paper's evaluation protocol and reports.
- ``cli``        the ``surgcalib`` command; parses and calls, computes nothing.
"""

__version__ = "0.1.0"
