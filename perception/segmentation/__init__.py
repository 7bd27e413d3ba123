"""Semantic segmentation: DeepLabv3+ with MobileNetV2 / ResNet-101 backbones."""
