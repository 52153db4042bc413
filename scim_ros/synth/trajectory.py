"""Camera paths through a room: smooth hand-held-like trajectories (closed orbits or open wanders) through
free space, looking at room content and often at the novel objects.

Waypoints are drawn in free space, joined by Catmull-Rom splines and resampled at constant speed; view
angles are splined too, so the camera pans smoothly and never swings through itself.
"""

from __future__ import annotations

import math

import numpy as np

from scim_ros.synth.room import Room


def _catmull(P: np.ndarray, s: np.ndarray, closed: bool) -> np.ndarray:
    """Uniform Catmull-Rom spline through the rows of P evaluated at parameters s (segment units)."""
    n = len(P)
    i = np.floor(s).astype(np.int64)
    t = (s - i)[:, None]
    if closed:
        idx = [(i - 1) % n, i % n, (i + 1) % n, (i + 2) % n]
    else:
        i = np.minimum(i, n - 2)
        t = (s - i)[:, None]
        idx = [np.clip(i - 1, 0, n - 1), i, np.clip(i + 1, 0, n - 1), np.clip(i + 2, 0, n - 1)]
    p0, p1, p2, p3 = (P[k] for k in idx)
    return 0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3)


def _spline_angle(a: np.ndarray, s: np.ndarray, closed: bool) -> np.ndarray:
    """Catmull-Rom through angles, each step taken the short way round (no seam for closed loops)."""
    steps = (np.diff(a) + np.pi) % (2 * np.pi) - np.pi
    u = np.concatenate([[a[0]], a[0] + np.cumsum(steps)])
    if not closed:
        return _catmull(u[:, None], s, False)[:, 0]
    close = (a[0] - u[-1] + np.pi) % (2 * np.pi) - np.pi
    turn = u[-1] + close - u[0]  # whole turns made by the loop
    ext = np.concatenate([[u[-1] - turn], u, [u[0] + turn, u[1] + turn]])
    return _catmull(ext[:, None], s + 1.0, False)[:, 0]


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose in the optical frame (z forward, x right, y down), world z up."""
    f = target - position
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(r) < 1e-6:
        r = np.array([1.0, 0.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        r, d = c * r + s * d, -s * r + c * d
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, position
    return T


def is_free(room: Room, p: np.ndarray, margin: float = 0.3) -> bool:
    """Whether a camera at ``p`` keeps 0.45 m from the walls and ``margin`` from every footprint whose top is
    less than 0.55 m below it."""
    L, W, _ = room.size
    if not (0.45 <= p[0] <= L - 0.45 and 0.45 <= p[1] <= W - 0.45):
        return False
    for x0, y0, x1, y1, top in room.footprints:
        if top > p[2] - 0.55 and x0 - margin < p[0] < x1 + margin and y0 - margin < p[1] < y1 + margin:
            return False
    return True


def make_trajectory(room: Room, rng: np.random.Generator, n_frames: int, kind: str) -> np.ndarray:
    """Smooth camera path (n x 4 x 4 camera-to-world) through free space looking at room content.

    ``orbit``: a closed loop around the room centre; ``wander``: an open path through random free spots.
    About half of the look-at targets are novel objects (when present) so they are seen often.
    """
    L, W, H = room.size
    best, best_bad = None, None
    for _attempt in range(12):
        if kind == "orbit":
            K = int(rng.integers(7, 11))
            th0, sense = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
            pts = []
            for k in range(K):
                th = th0 + sense * 2 * np.pi * k / K + rng.uniform(-0.15, 0.15)
                for r in rng.permutation(np.linspace(0.35, 0.9, 8)):
                    p = np.array([L / 2 + r * (L / 2 - 0.45) * math.cos(th), W / 2 + r * (W / 2 - 0.45) * math.sin(th),
                                  rng.uniform(1.25, 1.6)])
                    if is_free(room, p):
                        pts.append(p)
                        break
            closed = True
        else:
            K = int(rng.integers(6, 9))
            cand = []
            for _ in range(400):
                p = np.array([rng.uniform(0.45, L - 0.45), rng.uniform(0.45, W - 0.45), rng.uniform(1.2, 1.65)])
                if is_free(room, p) and all(np.linalg.norm(p[:2] - q[:2]) > 1.0 for q in cand):
                    cand.append(p)
                if len(cand) >= K:
                    break
            pts = [cand.pop(int(rng.integers(len(cand))))] if cand else []
            while cand:  # greedy nearest-neighbour tour
                j = int(np.argmin([np.linalg.norm(q - pts[-1]) for q in cand]))
                pts.append(cand.pop(j))
            closed = False
        if len(pts) < 3:
            continue
        P = np.array(pts)
        nseg = len(P) if closed else len(P) - 1
        dense_s = np.linspace(0, nseg, 40 * nseg, endpoint=not closed)
        dense = _catmull(P, dense_s, closed)
        bad = sum(not is_free(room, q, margin=0.15) for q in dense[::4])
        if best is None or bad < best_bad:
            best, best_bad = (P, closed, dense_s, dense), bad
        if bad == 0:
            break
    if best is None:  # degenerate room: a small circle in the middle
        a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
        P = np.c_[L / 2 + 0.5 * np.cos(a), W / 2 + 0.5 * np.sin(a), np.full(8, 1.4)]
        closed, nseg = True, 8
        dense_s = np.linspace(0, nseg, 40 * nseg, endpoint=False)
        best = (P, closed, dense_s, _catmull(P, dense_s, closed))
    P, closed, dense_s, dense = best
    # arc-length parameterisation -> n frames at constant speed
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    s_frames = np.interp(np.linspace(0, arc[-1], n_frames, endpoint=not closed), arc, dense_s)
    pos = _catmull(P, s_frames, closed)
    # targets: one per waypoint; novel objects get half of them (70 % with several novel classes),
    # cycling through the classes so that each is seen from several viewpoints
    novel_focus = [f for f in room.focus if f[1] in room.novel]
    other_focus = [f for f in room.focus if f[1] not in room.novel]
    novel_classes = sorted({c for _, c in novel_focus})
    pattern = (True, False) if len(novel_classes) <= 1 else (True, True, False)
    yaws, pitches, used = [], [], 0
    prev_yaw: float | None = None
    for k, p in enumerate(P):
        want_novel = bool(novel_focus) and (pattern[k % len(pattern)] or not other_focus)
        if want_novel:
            cls = novel_classes[used % len(novel_classes)]
            used += 1
            pool = [f for f in novel_focus if f[1] == cls]
        else:
            pool = other_focus
        # among targets at a sensible distance prefer small turns (hand-held scans pan smoothly)
        best_q, best_cost = None, np.inf
        for _, (q, _c) in enumerate(pool):
            dist = float(np.linalg.norm(q[:2] - p[:2]))
            if not 1.0 < dist < 4.5:
                continue
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            turn = 0.0 if prev_yaw is None else abs((yaw - prev_yaw + math.pi) % (2 * math.pi) - math.pi)
            cost = turn + rng.uniform(0, 0.8)
            if cost < best_cost:
                best_q, best_cost = q, cost
        if best_q is None:
            best_q = pool[int(rng.integers(len(pool)))][0] if pool else np.array([L / 2, W / 2, 0.9])
            if np.linalg.norm(best_q[:2] - p[:2]) < 0.6:
                best_q = np.array([L - p[0], W - p[1], 0.9])
        q = best_q + rng.normal(0, 0.08, 3)
        h = max(float(np.linalg.norm(q[:2] - p[:2])), 0.3)
        yaw = math.atan2(q[1] - p[1], q[0] - p[0])
        yaws.append(yaw)
        # pitch between 50 degrees down and 25 degrees up, like a hand-held scan
        pitches.append(float(np.clip(math.atan2(q[2] - p[2], h), math.radians(-50), math.radians(25))))
        prev_yaw = yaw
    # view angles are splined (unwrapped yaw; the loop closes on a whole number of turns): smooth
    # turns, and the view never swings through the camera as interpolated target points can
    yaw_f = _spline_angle(np.array(yaws), s_frames, closed)
    pitch_f = _catmull(np.array(pitches)[:, None], s_frames, closed)[:, 0]
    fwd = np.c_[np.cos(pitch_f) * np.cos(yaw_f), np.cos(pitch_f) * np.sin(yaw_f), np.sin(pitch_f)]
    roll_ph, roll_f = rng.uniform(0, 2 * np.pi), rng.uniform(1, 3)
    poses = np.empty((n_frames, 4, 4))
    for i in range(n_frames):
        roll = 0.04 * math.sin(roll_ph + 2 * np.pi * roll_f * i / max(n_frames, 1))
        poses[i] = look_at(pos[i], pos[i] + fwd[i], roll)
    return poses

