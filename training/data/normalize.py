"""The one image normalisation of the model input: uint8 RGB -> /255 -> ImageNet mean/std.

Trainer, evaluation and the ONNX export all call ``normalize_images``, so the network never sees
differently scaled pixels at inference than in training (the reference recipe: "/255 then
ImageNet mean/std, letterboxed").
"""

from __future__ import annotations

import torch

# RGB order, as the dataset's images are.
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


def normalize_images(images_uint8: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) uint8 RGB to float32 ``(x / 255 - mean) / std``.

    Only uint8 is accepted: a float tensor here is almost always an image normalised twice,
    which would silently shift every input the model sees.
    """
    if images_uint8.dtype != torch.uint8:
        raise TypeError(
            f"normalize_images takes the dataset's uint8 RGB images, got dtype {images_uint8.dtype}; "
            "pass Batch.images as loaded (it is normalised here, exactly once)"
        )
    if images_uint8.ndim < 3 or images_uint8.shape[-3] != 3:
        raise ValueError(f"normalize_images expects (..., 3, H, W) RGB images, got shape {tuple(images_uint8.shape)}")
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=images_uint8.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=images_uint8.device).view(3, 1, 1)
    return (images_uint8.to(torch.float32) / 255.0 - mean) / std
