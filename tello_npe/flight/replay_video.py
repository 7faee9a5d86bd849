"""`tello-npe replay FLIGHT.mcap --video OUT.mp4`: the logged camera frames with what the policy made of them.

One video frame per logged camera frame (`/camera/image`), shown for as long as the flight had it: the
frames keep their logged times (variable frame rate, H.264 in MP4 through PyAV's libx264), so the video plays
in the flight's own time and a video stall shows as a frozen picture (and is named on the frame that ends
it). Drawn over each frame with OpenCV: the time, the supervisor's state and reason, the horizontal distance to
the goal (from the mocap pose at the frame's time), and the policy's decision on that frame, if it made one:
the chosen action as velocities and both heads' Q-values as bars, the chosen level marked. A frame the policy
did not decide on (the supervisor was not flying, or the decision rate is below the video rate) shows the
last decision greyed, with its age.

The per-frame annotation (`frame_annotations`) is pure; `draw_overlay` and `write_video` do the pictures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from tello_npe.flight import log as flog

TIME_BASE = Fraction(1, 1000)  # ms: the video's timestamps
STALE_S = 0.5  # a decision older than this is shown as stale
FONT_SCALE_AT_480 = 0.5


@dataclass
class FrameInfo:
    """What is drawn on one camera frame; times in s since the log's start."""

    t: float
    state: str | None
    reason: str
    distance: float | None  # horizontal, to the goal, m
    decision_t: float | None  # the frame time of the decision shown
    action: tuple[int, int] | None
    q_forward: list[float] | None
    q_lateral: list[float] | None
    current: bool  # the decision is this frame's own
    gap_before: float  # s since the previous frame


def frame_annotations(data: flog.FlightLogData, goal=None) -> list[FrameInfo]:
    """Per logged camera frame, what the overlay shows (pure: read from the log)."""
    from tello_npe.flight.replay_plot import at_times

    all_times = [m.log_time for msgs in data.messages.values() for m in msgs]
    t0 = min(all_times) if all_times else 0
    sec = (lambda ns: (ns - t0) / 1e9)  # noqa: E731
    frames = data.topic(flog.CAMERA)
    states = [(m.log_time, m.data.get("state"), m.data.get("reason", "")) for m in data.topic(flog.SUPERVISOR)
              if m.data.get("changed") is not False]
    state_times = np.array([s[0] for s in states], dtype=np.int64)
    decisions = sorted((int(m.data.get("frame_ns", m.log_time)), m.data) for m in data.topic(flog.POLICY)
                       if m.data.get("action"))
    dec_times = np.array([d[0] for d in decisions], dtype=np.int64)
    drone = data.meta("flight", "drone", "tello1") or "tello1"
    poses = data.topic(flog.pose_topic(drone))
    pose_t = np.array([sec(p.log_time) for p in poses])
    pose_xy = np.array([[p.data.pose.position.x, p.data.pose.position.y] for p in poses]).reshape(-1, 2)
    out, prev = [], None
    for m in frames:
        ns = m.log_time
        i = int(np.searchsorted(state_times, ns, side="right")) - 1
        state, reason = (states[i][1], states[i][2]) if i >= 0 else (None, "")
        distance = None
        if goal is not None and len(pose_t):
            xy = at_times(pose_t, pose_xy, [sec(ns)])[0]
            distance = float(math.hypot(goal[0] - xy[0], goal[1] - xy[1]))
        j = int(np.searchsorted(dec_times, ns, side="right")) - 1
        action = qf = ql = dt = None
        current = False
        if j >= 0:
            d_ns, rec = decisions[j]
            dt = sec(d_ns)
            action = tuple(int(v) for v in rec["action"][:2])
            qf, ql = list(rec.get("q_forward") or []), list(rec.get("q_lateral") or [])
            current = d_ns == ns
        out.append(FrameInfo(sec(ns), state, reason, distance, dt, action, qf, ql, current,
                             0.0 if prev is None else (ns - prev) / 1e9))
        prev = ns
    return out


def _levels(data) -> tuple[list[float], float]:
    card = data.meta("flight", "model_card", {}) or {}
    levels = card.get("action_levels") or [-1.0, -0.5, 0.0, 0.5, 1.0]
    return [float(v) for v in levels], float(card.get("max_speed", 1.0) or 1.0)


def _text(img, text, org, scale, color=(255, 255, 255), thick=1) -> None:
    import cv2

    # a shadow one pixel down-right, same weight (a thicker outline renders wider than the text in OpenCV 5)
    cv2.putText(img, text, (org[0] + 1, org[1] + 1), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def _panel(img, x0, y0, x1, y1, alpha=0.55) -> None:
    """Darken a rectangle of img (in place) so that text over it reads on any picture."""
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(img.shape[1], x1), min(img.shape[0], y1)
    img[y0:y1, x0:x1] = (img[y0:y1, x0:x1].astype(np.float32) * (1 - alpha)).astype(np.uint8)


def _signed(v: float) -> str:
    return f"{v:+.1f}" if v else "0"


def draw_overlay(rgb: np.ndarray, info: FrameInfo, levels, max_speed: float, width: int = 720) -> np.ndarray:
    """One annotated frame: RGB uint8, resized to `width` (even height), text and bars drawn over it."""
    import cv2

    h, w = rgb.shape[:2]
    height = int(round(h * width / w / 2)) * 2
    img = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR if width > w else cv2.INTER_AREA)
    img = np.ascontiguousarray(img)
    k = width / 480.0
    fs = FONT_SCALE_AT_480 * k
    line = int(round(20 * k))
    # top: time, state, distance
    _panel(img, 0, 0, width, int(2.3 * line))
    state = info.state or "(no supervisor state yet)"
    reason = info.reason if len(info.reason) <= 60 else info.reason[:57] + "..."
    state_color = {"HOLDING": (255, 215, 80), "LANDING": (255, 170, 90), "EMERGENCY": (255, 90, 90)}.get(
        info.state or "", (255, 255, 255))
    _text(img, f"t {info.t:6.2f} s   {state}", (int(8 * k), line), fs, state_color)
    _text(img, reason, (int(8 * k), int(2.0 * line)), fs * 0.85, (220, 220, 220))
    dist = "distance to goal: n/a" if info.distance is None else f"distance to goal {info.distance:.2f} m"
    (tw, _), _ = cv2.getTextSize(dist, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
    _text(img, dist, (width - tw - int(8 * k), line), fs, (140, 255, 140))
    if info.gap_before > 0.5:
        msg = f"VIDEO GAP: no frame for {info.gap_before:.2f} s before this one"
        (tw, _), _ = cv2.getTextSize(msg, cv2.FONT_HERSHEY_SIMPLEX, fs, 2)
        y = height // 2
        _panel(img, 0, y - line, width, y + int(0.6 * line), 0.65)
        _text(img, msg, ((width - tw) // 2, y), fs, (255, 90, 90), 2)
    # bottom: action and Q-value bars
    if info.action is None:
        _panel(img, 0, height - int(1.5 * line), width, height, 0.6)
        _text(img, "no policy decision yet", (int(8 * k), height - int(0.45 * line)), fs, (200, 200, 200))
        return img
    bottom = int(5.4 * line)
    _panel(img, 0, height - bottom, width, height, 0.6)
    y_text = height - bottom + int(0.95 * line)
    grey = not info.current and (info.decision_t is None or info.t - info.decision_t > STALE_S)
    color = (150, 150, 150) if grey else (255, 255, 255)
    f_i, l_i = info.action
    vf = levels[f_i] * max_speed if 0 <= f_i < len(levels) else math.nan
    vl = levels[l_i] * max_speed if 0 <= l_i < len(levels) else math.nan
    side = " (left)" if vl > 0 else " (right)" if vl < 0 else ""
    age = "" if info.current else f"   decision {info.t - info.decision_t:.2f} s old"
    _text(img, f"action: forward {_signed(vf)} m/s, lateral {_signed(vl)} m/s{side}{age}", (int(8 * k), y_text),
          fs, (255, 200, 60) if not grey else color)
    heads = (("forward head: Q per level (m/s)", info.q_forward, f_i),
             ("lateral head: Q per level (m/s, + left)", info.q_lateral, l_i))
    gap = int(16 * k)
    col_w = (width - 2 * int(8 * k) - gap) // 2
    for h_i, (name, q, chosen) in enumerate(heads):
        x0 = int(8 * k) + h_i * (col_w + gap)
        _text(img, name, (x0, y_text + line), fs * 0.72, color)
        if not q:
            continue
        q = np.asarray(q, dtype=float)
        finite = np.isfinite(q)
        lo, hi = (float(q[finite].min()), float(q[finite].max())) if finite.any() else (0.0, 1.0)
        lo, hi = min(lo, 0.0), max(hi, 0.0)
        span = max(hi - lo, 1e-6)
        bar_w = col_w // len(q)
        top, bot = y_text + int(2.0 * line), height - int(1.2 * line)
        zero_y = int(round(bot - (0.0 - lo) / span * (bot - top)))
        for i, v in enumerate(q):
            bx = x0 + i * bar_w
            fill = ((255, 200, 60) if i == chosen else (110, 160, 230)) if not grey else (120, 120, 120)
            val = f"{v:+.2f}" if np.isfinite(v) else "nan"
            _text(img, val, (bx + int(4 * k), y_text + int(1.75 * line)), fs * 0.62,
                  (255, 200, 60) if i == chosen and not grey else color)
            if np.isfinite(v):
                vy = int(round(bot - (v - lo) / span * (bot - top)))
                cv2.rectangle(img, (bx + 3, min(vy, zero_y)), (bx + bar_w - 3, max(vy, zero_y) + 1), fill, -1)
            if i == chosen:
                cv2.rectangle(img, (bx + 1, top - 1), (bx + bar_w - 1, bot + 1), (255, 255, 255), 1)
            label = f"{levels[i] * max_speed:+.1f}" if i < len(levels) else str(i)
            _text(img, label, (bx + int(6 * k), height - int(0.35 * line)), fs * 0.72, color)
        cv2.line(img, (x0, zero_y), (x0 + bar_w * len(q), zero_y), (200, 200, 200), 1)
    return img


def write_video(data: flog.FlightLogData, out: str | Path, goal=None, width: int = 720, crf: int = 23) -> dict:
    """Write the annotated camera frames of `data` to `out` (MP4, H.264, variable frame rate: each frame at its
    logged time). Raises ValueError when the log has no camera frames; returns frames written and duration."""
    import av

    frames = data.topic(flog.CAMERA)
    if not frames:
        raise ValueError(f"{data.path}: the log has no camera frames ({flog.CAMERA}): nothing for --video")
    infos = frame_annotations(data, goal)
    levels, max_speed = _levels(data)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    t_first = frames[0].log_time
    gaps = np.diff([m.log_time for m in frames]) / 1e9
    rate = int(round(1.0 / float(np.median(gaps)))) if len(gaps) and np.median(gaps) > 0 else 30
    container = av.open(str(out), "w")
    written, last_pts, height = 0, -1, None
    try:
        stream = None
        for m, info in zip(frames, infos):
            try:
                rgb = flog.decode_jpeg(m.data)
            except ValueError:
                continue  # an undecodable frame: left out (the count says so)
            img = draw_overlay(rgb, info, levels, max_speed, width)
            if stream is None:
                height = img.shape[0]
                stream = container.add_stream("libx264", rate=max(1, min(rate, 120)))
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                stream.time_base = TIME_BASE
                stream.codec_context.time_base = TIME_BASE
                stream.options = {"crf": str(int(crf)), "preset": "veryfast"}
            elif img.shape[0] != height:
                import cv2

                img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            pts = max(last_pts + 1, int(round((m.log_time - t_first) / 1e6)))
            frame.pts, frame.time_base, last_pts = pts, TIME_BASE, pts
            for packet in stream.encode(frame):
                container.mux(packet)
            written += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    finally:
        container.close()
    if written == 0:
        out.unlink(missing_ok=True)
        raise ValueError(f"{data.path}: none of the {len(frames)} camera frames could be decoded")
    return {"path": str(out), "frames": written, "duration_s": round(last_pts / 1000.0, 3),
            "skipped": len(frames) - written, "size": [width, height]}


__all__ = ["FrameInfo", "draw_overlay", "frame_annotations", "write_video"]
