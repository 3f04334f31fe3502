#!/usr/bin/env python3
"""Export NAVSIM / OpenScene scenes, with nuPlan's 10 Hz CAM_F0 frames, to uniworld scene folders.

    python3 scripts/navsim_export.py --navsim-logs DIR --nuplan-db DIR --nuplan-sensor-blobs DIR \\
        --maps DIR --out DIR [--tokens T1,T2,...] [--navsim-sensor-blobs DIR --allow-2hz]

Needs scripts/requirements.txt (scripts/setup.sh makes a venv with it). Neither navsim nor the
nuplan-devkit is needed. See README "Run on NAVSIM" and scripts/uniworld_export/ for the mapping.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from uniworld_export import gpkg, openscene  # noqa: E402
from uniworld_export import scene as scene_mod  # noqa: E402
from uniworld_export.errors import ExportError, SkipScene  # noqa: E402
from uniworld_export.nuplan_db import LogDb  # noqa: E402


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--navsim-logs", required=True, help="DIR/<log_name>.pkl: OpenScene frame dicts at 2 Hz")
    p.add_argument("--nuplan-db", required=True, help="DIR/<log_name>.db: nuPlan SQLite logs (10 Hz CAM_F0 images, ego poses)")
    p.add_argument("--nuplan-sensor-blobs", help="root the DB's image.filename_jpg paths are relative to")
    p.add_argument("--maps", required=True, help="DIR/<map_location>/<version>/map.gpkg")
    p.add_argument("--out", required=True, help="DIR/<token>/scene.json + frames/")
    p.add_argument("--tokens", help="comma-separated scene tokens (default: every frame with 2 s of history and 5 s of future)")
    p.add_argument("--navsim-sensor-blobs", help="NAVSIM's <split> sensor_blobs folder (2 Hz keyframe images)")
    p.add_argument("--allow-2hz", action="store_true", help="without nuPlan blobs: hold the 2 Hz frames to 10 Hz, marked degraded")
    p.add_argument("--max-frame-offset-ms", type=float, default=50.0,
                   help="refuse a scene whose nearest CAM_F0 image is further than this from a wanted time (default 50)")
    p.add_argument("--force", action="store_true", help="replace scene folders that already exist")
    a = p.parse_args(argv)
    if not (math.isfinite(a.max_frame_offset_ms) and 0 < a.max_frame_offset_ms <= 1000):
        p.error(f"--max-frame-offset-ms {a.max_frame_offset_ms}: expected milliseconds in (0, 1000]")
    if not a.nuplan_sensor_blobs and not (a.allow_2hz and a.navsim_sensor_blobs):
        p.error("--nuplan-sensor-blobs is required (or --navsim-sensor-blobs DIR --allow-2hz, marked degraded)")
    for name in ("navsim_logs", "nuplan_db", "maps", "nuplan_sensor_blobs", "navsim_sensor_blobs"):
        d = getattr(a, name)
        if d is not None and not os.path.isdir(d):
            p.error(f"--{name.replace('_', '-')} {d}: not a directory")
    return a


class Progress:
    """A one-line progress bar on stderr (a plain line per scene when stderr is not a terminal)."""

    def __init__(self, total: int):
        self.total, self.done, self.start = total, 0, time.monotonic()
        self.tty = sys.stderr.isatty()

    def step(self, label: str):
        self.done += 1
        n = 30 * self.done // max(self.total, 1)
        line = f"[{'#' * n}{'.' * (30 - n)}] {self.done}/{self.total} {time.monotonic() - self.start:.0f}s {label}"
        sys.stderr.write(("\r" + line[:100].ljust(100)) if self.tty else line + "\n")
        sys.stderr.flush()

    def end(self):
        if self.tty:
            sys.stderr.write("\n")


def plan(args) -> list[tuple[str, list[dict], int]]:
    """(log name, its frames, index) of every scene to export."""
    wanted = set(t.strip() for t in args.tokens.split(",") if t.strip()) if args.tokens else None
    logs = sorted(f for f in os.listdir(args.navsim_logs) if f.endswith(".pkl"))
    if not logs:
        raise ExportError(f"{args.navsim_logs}: no <log_name>.pkl files")
    jobs, found = [], set()
    for name in logs:
        frames = openscene.load_log(os.path.join(args.navsim_logs, name))
        log = name[:-4]
        for i, f in enumerate(frames):
            tok = str(f["token"])
            if wanted is not None:
                if tok in wanted:
                    jobs.append((log, frames, i))
                    found.add(tok)
            elif openscene.qualifies(frames, i):
                jobs.append((log, frames, i))
    if wanted is not None and wanted - found:
        missing = sorted(wanted - found)
        raise ExportError(f"--tokens: {len(missing)} not found in any log of {args.navsim_logs}: {', '.join(missing[:5])}")
    return jobs


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv=None) -> int:
    args = parse_args(argv)
    # SIGTERM stops like Ctrl-C: the scene being written is removed (scene.write cleans up).
    signal.signal(signal.SIGTERM, _interrupt)
    opts = scene_mod.Options(args.nuplan_sensor_blobs, args.navsim_sensor_blobs, args.allow_2hz, args.max_frame_offset_ms)
    try:
        jobs = plan(args)
        os.makedirs(args.out, exist_ok=True)
        maps, dbs, written, skipped = {}, {}, 0, Counter()
        progress = Progress(len(jobs))
        try:
            for log, frames, i in jobs:
                tok = str(frames[i]["token"])
                try:
                    if log not in dbs:
                        dbs[log] = LogDb(os.path.join(args.nuplan_db, f"{log}.db"))
                    path = gpkg.map_path(args.maps, str(frames[i]["map_location"]))
                    if path not in maps:
                        maps[path] = gpkg.NuplanMap(path)
                    s, images, prov = scene_mod.build(log, frames, i, dbs[log], maps[path], opts)
                    scene_mod.write(args.out, tok, s, images, prov, args.force)
                    written += 1
                except SkipScene as e:
                    skipped[e.reason] += 1
                    sys.stderr.write(f"\nskipped {e}\n")
                progress.step(tok)
        finally:
            progress.end()
            for db in dbs.values():
                db.close()
    except ExportError as e:
        sys.stderr.write(f"error: {e}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("\ninterrupted: scenes written so far are whole; the one in progress was removed\n")
        return 130
    why = ", ".join(f"{n} {r}" for r, n in skipped.most_common()) or "none"
    print(f"scenes written: {written}; skipped: {sum(skipped.values())} ({why}); out: {args.out}")
    return 0 if written or not jobs else 2


if __name__ == "__main__":
    sys.exit(main())
