"""The network: a U-Net feature extractor on a ResNet, the regression head, and the feature
bank (docs/method.md sections 4 and 5).

Layering: ``resnet`` builds the backbone (torchvision's, or its in-package twin when
torchvision does not import); ``context`` the optional global-context stage (self-attention
over the bottleneck's cells); ``unet`` the feature extractor; ``head`` the iterative
regressor; ``net.NBFNet`` both in one module; ``bank.FeatureBank`` the kernel features and
background queue; ``identify`` the kernel-identification accuracy. Tensors in, tensors out:
this package never imports ``nbf.data`` or ``nbf.train``.
"""

from .bank import FeatureBank, id_sums, label_ids, sample_background
from .head import IterativeRegressor
from .identify import kernel_identification
from .net import NBFNet, NetConfig, NetOutput, load_pretrained
from .unet import UNet, load_backbone_weights

__all__ = ["NBFNet", "NetConfig", "NetOutput", "FeatureBank", "UNet", "IterativeRegressor",
           "load_pretrained", "load_backbone_weights", "kernel_identification", "label_ids",
           "id_sums", "sample_background"]
