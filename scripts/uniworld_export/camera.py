"""CAM_F0 images and intrinsics at uniworld's two sizes (upstream resizes the raw JPEG straight to
each size with bicubic filtering and does not undistort)."""

from __future__ import annotations

import os

from PIL import Image

from .errors import ExportError

CONTEXT_SIZE = (448, 256)
DYNAMIC_SIZE = (224, 128)
# A CAM_F0 JPEG is ~0.5 MB; anything past this is not a camera frame.
MAX_JPEG_BYTES = 32 << 20
# 1920x1080 is nuPlan's CAM_F0; refuse absurd sizes before decoding (decompression bombs).
MAX_PIXELS = 8192 * 8192


def scale_intrinsics(k, width: int, height: int, to=CONTEXT_SIZE) -> dict:
    """K (3x3) at width x height -> uniworld's camera dict fields at `to` (fx, fy, cx, cy)."""
    sx, sy = to[0] / width, to[1] / height
    return {"fx": float(k[0][0]) * sx, "fy": float(k[1][1]) * sy, "cx": float(k[0][2]) * sx, "cy": float(k[1][2]) * sy}


def load_jpeg(path: str, expect_size: tuple[int, int] | None) -> Image.Image:
    """Opens one camera JPEG, checking it is a bounded regular file of the expected size."""
    if not os.path.isfile(path):
        raise ExportError(f"{path}: camera image not found")
    size = os.path.getsize(path)
    if size > MAX_JPEG_BYTES:
        raise ExportError(f"{path}: {size} bytes, more than a camera frame may have ({MAX_JPEG_BYTES})")
    try:
        img = Image.open(path)
        if img.width * img.height > MAX_PIXELS:
            raise ExportError(f"{path}: {img.width}x{img.height} pixels, more than {MAX_PIXELS}")
        img = img.convert("RGB")
    except ExportError:
        raise
    except Exception as e:  # PIL raises many types for corrupt files
        raise ExportError(f"{path}: cannot decode image: {e}") from e
    if expect_size is not None and img.size != tuple(expect_size):
        raise ExportError(f"{path}: is {img.width}x{img.height}, expected {expect_size[0]}x{expect_size[1]} (camera.width x height)")
    return img


def resize_both(img: Image.Image) -> tuple[Image.Image, Image.Image]:
    """The contextual (448x256) and dynamic (224x128) frames, each straight from the source."""
    return img.resize(CONTEXT_SIZE, Image.BICUBIC), img.resize(DYNAMIC_SIZE, Image.BICUBIC)
