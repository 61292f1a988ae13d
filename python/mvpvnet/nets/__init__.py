"""The networks: the ResNet backbone, PVNet's segmentation and vector-field heads, the training loss and
the inference copy with batch norms folded into the convolutions."""
from .fuse import fuse_conv_bn, inference_copy
from .losses import LossTerms, pvnet_loss, vector_field_target
from .pvnet import IMAGENET_MEAN, IMAGENET_STD, PVNet, PVNetOutput, count_parameters, normalize_rgb
from .resnet import IMAGENET_URLS, ResNetBackbone, imagenet_weights_path, stage_channels

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "IMAGENET_URLS", "LossTerms", "PVNet", "PVNetOutput", "ResNetBackbone",
           "count_parameters", "fuse_conv_bn", "imagenet_weights_path", "inference_copy", "normalize_rgb",
           "pvnet_loss", "stage_channels", "vector_field_target"]
