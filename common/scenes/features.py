"""Feature extractors that turn first-person frames into the vectors stored as ``resnet_feature``.

The key keeps its public name so that real dumps and generated scenes load the same way; the file's
``feature_extractor`` attribute says which extractor actually wrote it. See docs/scenes.md for why
``tinyimage`` is the default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np


class FeatureExtractor(Protocol):
    name: str  # written to the scene file's `feature_extractor` attribute

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 frames -> (B, D) float32 features."""
        ...


class FeatureExtractorError(RuntimeError):
    """An extractor that cannot run here; the message says what is missing."""


class TinyImage:
    """Torralba et al.'s "tiny image" descriptor: the frame box-filtered down to 32x24 RGB, in [0, 1].

    It needs no weights, is deterministic, and keeps the layout of a view (what is where), which is
    what tells neighbouring grid states apart.
    """

    def __init__(self, width: int = 32, height: int = 24):
        self.width, self.height = width, height
        self.name = f"tinyimage-{width}x{height}-rgb"

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        from PIL import Image

        out = np.empty((len(frames), self.height * self.width * 3), dtype=np.float32)
        for i, frame in enumerate(frames):
            small = Image.fromarray(frame).resize((self.width, self.height), Image.Resampling.BOX)
            out[i] = np.asarray(small, dtype=np.float32).ravel() / 255.0
        return out


class ResNet50:
    """ImageNet ResNet-50 global-average-pooled features (2048-d), as in the public dumps.

    Needs torchvision and a local weights file (torchvision's ``resnet50`` state dict); nothing is
    downloaded.
    """

    def __init__(self, weights: str | Path | None, device: str | None = None):
        if weights is None:
            raise FeatureExtractorError(
                "the resnet50 extractor needs --weights PATH: a local torchvision ResNet-50 ImageNet state dict "
                "(nothing is downloaded)"
            )
        weights = Path(weights)
        if not weights.is_file():
            raise FeatureExtractorError(f"the resnet50 extractor's weights file {weights} does not exist")
        try:
            import torch
            import torchvision
        except Exception as exc:  # torchvision fails to import beside some CPU torch builds
            raise FeatureExtractorError(
                f"the resnet50 extractor needs torchvision, which does not import here ({exc.__class__.__name__}: "
                f"{exc})"
            ) from None
        self._torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        model = torchvision.models.resnet50(weights=None)
        try:
            model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
        except Exception as exc:
            raise FeatureExtractorError(
                f"{weights} is not a torchvision ResNet-50 state dict ({exc.__class__.__name__}: {exc})"
            ) from None
        model.fc = torch.nn.Identity()
        self.model = model.eval().to(self.device)
        self.name = f"resnet50-imagenet:{weights.name}"
        self._mean = torch.tensor([0.485, 0.456, 0.406], device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor([0.229, 0.224, 0.225], device=self.device).view(1, 3, 1, 1)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
            x = torch.nn.functional.interpolate(
                x, size=(224, 224), mode="bilinear", antialias=True, align_corners=False
            )
            return self.model((x - self._mean) / self._std).float().cpu().numpy()


EXTRACTORS = ("tinyimage", "resnet50")
DEFAULT_EXTRACTOR = "tinyimage"


def make_extractor(name: str, weights: str | Path | None = None) -> FeatureExtractor:
    if name == "tinyimage":
        return TinyImage()
    if name == "resnet50":
        return ResNet50(weights)
    raise FeatureExtractorError(f"unknown feature extractor {name!r}; choose from {', '.join(EXTRACTORS)}")
