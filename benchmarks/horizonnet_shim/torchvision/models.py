"""ResNet-50 in torchvision's layout (conv1, bn1, relu, maxpool, layer1..4, avgpool, fc)."""

from __future__ import annotations

from types import SimpleNamespace

import torch
from torch import nn

ResNet50_Weights = SimpleNamespace(IMAGENET1K_V1=None, DEFAULT=None)
DenseNet121_Weights = SimpleNamespace(IMAGENET1K_V1=None, DEFAULT=None)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_c: int, c: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_c, c, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c)
        self.conv2 = nn.Conv2d(c, c, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c)
        self.conv3 = nn.Conv2d(c, 4 * c, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(4 * c)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet(nn.Module):
    def __init__(self, layers: tuple[int, int, int, int] = (3, 4, 6, 3), num_classes: int = 1000) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self._in_c = 64
        self.layer1 = self._layer(64, layers[0], 1)
        self.layer2 = self._layer(128, layers[1], 2)
        self.layer3 = self._layer(256, layers[2], 2)
        self.layer4 = self._layer(512, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(2048, num_classes)

    def _layer(self, c: int, n: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self._in_c != 4 * c:
            down = nn.Sequential(nn.Conv2d(self._in_c, 4 * c, 1, stride=stride, bias=False), nn.BatchNorm2d(4 * c))
        blocks = [Bottleneck(self._in_c, c, stride, down)]
        self._in_c = 4 * c
        blocks += [Bottleneck(self._in_c, c) for _ in range(1, n)]
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet50(*_args, weights=None, pretrained: bool = False, **_kwargs) -> ResNet:
    """Random weights always (nothing is downloaded)."""
    return ResNet()
