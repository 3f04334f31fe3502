#!/usr/bin/env python3
"""Depth Anything 3, run offline over uniworld scene folders: frames/depth_NN.png in metres.

    python3 scripts/depth_da3.py --scenes DIR [--model NAME] [--device cuda|cpu] [--force]

DIR is one scene folder or a folder of them. Writes each scene's frames/depth_NN.png (16-bit:
metres x 256, 65535 = no surface; README "Scene format") through temporary names, and records the
model in provenance.json (`depth_model`). Needs the `depth_anything_3` package (ByteDance-Seed's
Depth-Anything-3, with torch; not on PyPI: install it from its repository where it is available)
and its weights, GPU or CPU.

Which model gives metric depth: `depth-anything/DA3NESTED-GIANT-LARGE` (the default) predicts
metres directly; `depth-anything/DA3METRIC-LARGE` predicts a focal-normalised depth that is
metres = fx * output / 300, fx in pixels at the processed resolution (done here from the scene's
camera); the other DA3 models (DA3-GIANT, DA3-LARGE, DA3-BASE, DA3MONO-LARGE) give relative
depth, refused unless --allow-relative (then the PNGs are not metres and provenance says so).
Upstream cached DA3 depth per camera image, with DA3's input preprocessing at process_res
(256, 448) by `upper_bound_resize`, then resized it bicubic to 256x448 and 128x224 like the RGB
frames (reference uniworld-vla.md §8.1; its exact DA3 call is not in the released tree). Here the
448x256 scene frame is the input, at process_res 448, and the output is resized to 448x256.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
from PIL import Image

METRIC_DIRECT = {"depth-anything/DA3NESTED-GIANT-LARGE"}
METRIC_FOCAL = {"depth-anything/DA3METRIC-LARGE"}
DEPTH_SCALE = 256.0
DEPTH_NONE = 65535
FRAMES = 60
# DA3 sky / invalid predictions and anything past this range are stored as "no surface".
MAX_DEPTH_M = 200.0


def encode(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> the scene format's 16-bit values (non-finite, <= 0 or beyond range: none)."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= MAX_DEPTH_M)
    out = np.full(d.shape, DEPTH_NONE, dtype=np.uint16)
    out[ok] = np.clip(np.round(d[ok] * DEPTH_SCALE), 1, DEPTH_NONE - 1).astype(np.uint16)
    return out


def scene_dirs(root: str) -> list[str]:
    if os.path.isfile(os.path.join(root, "scene.json")):
        return [root]
    dirs = sorted(os.path.join(root, d) for d in os.listdir(root) if os.path.isfile(os.path.join(root, d, "scene.json")))
    if not dirs:
        raise SystemExit(f"error: {root}: no scene.json here or in its subfolders")
    return dirs


def load_model(name: str, device: str):
    try:
        from depth_anything_3.api import DepthAnything3
    except ImportError as e:
        raise SystemExit(
            f"error: Depth Anything 3 is not installed ({e}); install ByteDance-Seed/Depth-Anything-3 and its weights "
            "where you run this (README 'Run on NAVSIM', depth step)") from e
    model = DepthAnything3.from_pretrained(name)
    return model.to(device) if hasattr(model, "to") else model


def depth_of(model, name: str, image: Image.Image, fx: float) -> np.ndarray:
    """Metric depth (H, W) at the image's size for one frame."""
    pred = model.inference([image], process_res=image.width)
    raw = np.asarray(pred.depth, dtype=np.float64)
    raw = raw[0] if raw.ndim == 3 else raw
    if name in METRIC_FOCAL:
        fx_processed = fx * raw.shape[1] / image.width
        raw = fx_processed * raw / 300.0
    if raw.shape != (image.height, image.width):
        raw = np.asarray(Image.fromarray(raw.astype(np.float32), mode="F").resize(image.size, Image.BICUBIC), dtype=np.float64)
    return raw


def process(scene: str, model, name: str, force: bool, relative: bool) -> int:
    with open(os.path.join(scene, "scene.json")) as f:
        meta = json.load(f)
    fx = float(meta["camera"]["fx"])
    if not (math.isfinite(fx) and fx > 0):
        raise SystemExit(f"error: {scene}/scene.json: field `camera.fx`: {fx}, expected a positive focal length")
    frames = os.path.join(scene, "frames")
    if not force and os.path.exists(os.path.join(frames, "depth_00.png")):
        print(f"{scene}: depth exists, kept (pass --force to recompute)")
        return 0
    written = []
    try:
        for i in range(FRAMES):
            img = Image.open(os.path.join(frames, f"rgb_{i:02d}.png")).convert("RGB")
            d = encode(depth_of(model, name, img, fx))
            tmp = os.path.join(frames, f".depth_{i:02d}.png.partial")
            Image.fromarray(d).save(tmp, format="PNG")
            written.append(tmp)
        for i, tmp in enumerate(written):
            os.replace(tmp, os.path.join(frames, f"depth_{i:02d}.png"))
    except BaseException:
        for tmp in written:
            if os.path.exists(tmp):
                os.remove(tmp)
        raise
    prov_path = os.path.join(scene, "provenance.json")
    prov = {"exporter": "unknown"}
    if os.path.exists(prov_path):
        with open(prov_path) as f:
            prov = json.load(f)
    prov["depth_model"] = name + (" (RELATIVE depth: not metres)" if relative else "")
    with open(prov_path + ".tmp", "w") as f:
        json.dump(prov, f, indent=1)
    os.replace(prov_path + ".tmp", prov_path)
    print(f"{scene}: {FRAMES} depth maps from {name}")
    return FRAMES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenes", required=True, help="a scene folder or a folder of scene folders")
    p.add_argument("--model", default="depth-anything/DA3NESTED-GIANT-LARGE")
    p.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    p.add_argument("--force", action="store_true", help="recompute depth maps that exist")
    p.add_argument("--allow-relative", action="store_true", help="accept a relative-depth model (the maps are then not metres)")
    a = p.parse_args(argv)
    relative = a.model not in METRIC_DIRECT | METRIC_FOCAL
    if relative and not a.allow_relative:
        p.error(f"--model {a.model}: not a metric DA3 model ({', '.join(sorted(METRIC_DIRECT | METRIC_FOCAL))}); "
                "pass --allow-relative to write relative depth anyway")
    if not os.path.isdir(a.scenes):
        p.error(f"--scenes {a.scenes}: not a directory")
    scenes = scene_dirs(a.scenes)
    device = a.device
    if device is None:
        try:
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        except ImportError:
            device = "cpu"
    model = load_model(a.model, device)
    try:
        total = sum(process(s, model, a.model, a.force, relative) for s in scenes)
    except KeyboardInterrupt:
        sys.stderr.write("interrupted: no partial depth maps were left\n")
        return 130
    print(f"depth maps written: {total} in {len(scenes)} scenes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
