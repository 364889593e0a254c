"""The digital twin of the paper's rig: eye, needle, robot, microscope camera and galvo-steered OCT.

Simulated drivers (``shared.twin.drivers``) register as the ``"sim"`` backends of
``shared.devices``; ground truth (``shared.twin.truth``) is for those backends and evaluation only.
Datasets (``shared.twin.dataset``) and a gallery (``shared.twin.gallery``) are rendered from the same
models.  Configuration: ``shared/twin/config/rig.yaml`` and ``eyes.yaml``.
"""

from shared.twin.config import EyeParams, TwinConfig, load_eye_params, load_twin_config
from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth

__all__ = ["EyeParams", "Rig", "ToolTruth", "TwinConfig", "load_eye_params", "load_twin_config"]
