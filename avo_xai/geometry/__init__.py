"""SE(3) geometry: exp/log maps, inverse, composition, adjoint, and pose <-> increment
conversion. Twists are xi = (rho, phi), translation first. numpy or torch in, the same kind out."""

from avo_xai.geometry.se3 import (
                                  rotation_angle,
                                  se3_adjoint,
                                  se3_compose,
                                  se3_exp,
                                  se3_inverse,
                                  se3_log,
                                  so3_exp,
                                  so3_hat,
                                  so3_log,
)
from avo_xai.geometry.trajectory import (
                                  integrate_increments,
                                  integrate_xi,
                                  mirror_poses,
                                  relative_poses,
                                  targets_from_poses,
)

__all__ = [
                                  "integrate_increments",
                                  "integrate_xi",
                                  "mirror_poses",
                                  "relative_poses",
                                  "rotation_angle",
                                  "se3_adjoint",
                                  "se3_compose",
                                  "se3_exp",
                                  "se3_inverse",
                                  "se3_log",
                                  "so3_exp",
                                  "so3_hat",
                                  "so3_log",
                                  "targets_from_poses",
]
