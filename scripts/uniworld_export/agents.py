"""Agent tracks at the scene's 70 times (t-1.9 … t+5.0, 10 Hz) from the 2 Hz keyframe boxes, as
navsim's metric cache builds its observation: per track, linear interpolation between the
keyframes it is seen in (heading unwrapped); outside that span it is absent (`valid: false`);
a track seen once is held at every time; static objects have zero velocity."""

from __future__ import annotations

import numpy as np

from .openscene import annotations, ego_pose
from .se2 import SceneFrame, interpolate, rotate

STATIC = {"traffic_cone", "barrier", "czone_sign", "generic_object"}


def tracks(keyframes: list[dict], keyframe_times_s, state_times_s, frame: SceneFrame, where: str) -> list[dict]:
    seen: dict[str, dict] = {}
    for f, t in zip(keyframes, keyframe_times_s):
        pose = ego_pose(f)
        ids, names, boxes, vel = annotations(f, f"{where}: keyframe {f['token']}")
        if not ids:
            continue
        # Box centre and velocity in the keyframe's rear-axle frame -> global -> scene frame.
        centre = frame.point(pose.compose(boxes[:, :2]))
        yaw = frame.heading(boxes[:, 6] + pose.heading)
        v = frame.vector(rotate(pose.heading, vel))
        for k, tok in enumerate(ids):
            tr = seen.setdefault(tok, {"kind": names[k], "size": boxes[k, 3:6], "t": [], "rows": []})
            if names[k] in STATIC:
                v[k] = 0.0
            tr["t"].append(t)
            tr["rows"].append([centre[k, 0], centre[k, 1], yaw[k], v[k, 0], v[k, 1]])
    out = []
    for tok, tr in seen.items():
        if len(tr["t"]) == 1:
            states = np.repeat(np.asarray(tr["rows"]), len(state_times_s), axis=0)
        else:
            states = interpolate(state_times_s, tr["t"], tr["rows"], heading_column=2)
        valid = np.all(np.isfinite(states), axis=1)
        # Unobserved states keep the nearest observed box (finite numbers for the reader).
        first = int(np.argmax(valid))
        last = len(valid) - 1 - int(np.argmax(valid[::-1]))
        states[:first] = states[first]
        states[last + 1:] = states[last]
        length, width, height = (float(x) for x in tr["size"])
        out.append({
            "id": tok,
            "kind": tr["kind"],
            "length": length,
            "width": width,
            "height": height,
            "states": [
                {"x": s[0], "y": s[1], "heading": s[2], "vx": s[3], "vy": s[4], **({} if ok else {"valid": False})}
                for s, ok in zip(states.tolist(), valid.tolist())
            ],
        })
    return out
