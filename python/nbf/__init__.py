"""nbf: 3D-aware Neural Body Fitting (3DNBF, ICCV 2023) on a fast Gaussian-volume renderer.

Subpackages (each depends only on those before it and on ``nbf_ext``'s public functions):
``body`` (SMPL-layout body model, the shipped Anny-derived template), ``nbv`` (Neural Body
Volume: Gaussian kernels, limbs and orientation weights), ``data`` (synthetic engine, real
loaders, crop/augmentation/occlusion), ``model`` (U-Net features, regression head, feature
bank), ``train`` (losses, checkpoints, the ``nbf train`` loop). ``errors`` holds the
exceptions a user sees; ``nbf.cli`` prints each as one line.
"""

__version__ = "0.1.0"
