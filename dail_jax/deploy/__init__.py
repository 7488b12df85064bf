"""Deployment (docs/EXPORT.md).

export      a checkpoint -> a self-contained artifact (StableHLO or ONNX), checked on export
runtime     what runs next to the robot: ``Policy.load(artifact)``, ``Policy.act``
robot       the ``Robot`` protocol and the 10 Hz control loop

``runtime`` and ``robot`` import only the standard library and numpy, and so does this face
(``from dail_jax.deploy import Policy`` works on a robot PC); ``export`` needs the training stack.
"""

from dail_jax.deploy.robot import *  # noqa: F401,F403
from dail_jax.deploy.runtime import *  # noqa: F401,F403
