"""``nbf eval`` with the angle-limit prior as it was before it read both Euler branches: the
principal triple only (y in [−π/2, π/2]), so an elbow bent past 90° (legal in the table) paid
the excess of its other-branch angles. The baseline arm of the prior fix's A/B
(experiments/device_ab_second_start.sh); arguments are ``nbf eval``'s.

    PYTHONPATH=python:. python experiments/eval_principal_euler_prior.py --num 16 ... --out DIR
"""

import sys

import torch

from nbf.cli import main
from nbf.fit import priors as P


def principal_angle_limit_prior(body_pose_mats: torch.Tensor, limits: torch.Tensor
                                ) -> torch.Tensor:
    """Σ squared excess of the principal Euler triple beyond the limits [B]."""
    e = P.matrix_to_euler_xyz(body_pose_mats)
    under = torch.relu(limits[..., 0] - e)
    over = torch.relu(e - limits[..., 1])
    return (under.pow(2) + over.pow(2)).sum((1, 2))


if __name__ == "__main__":
    P.angle_limit_prior = principal_angle_limit_prior  # the fitter reads it from the module
    sys.exit(main(["eval", *sys.argv[1:]]))
