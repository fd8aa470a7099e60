"""Episode videos (`tlcbench run --videos`): what the policy saw, every step, as an MP4 and a first-frame PNG.

Filming renders both cameras on every step (otherwise only the frames the policy reads are rendered), so it costs
what eager rendering costs; without `--videos` nothing is rendered for it. The frames are those after the
observation perturbations, shown upright with the agentview left of the wrist camera. A worker encodes them
(H.264, in memory) and hands the bytes back with the record under
`MEDIA_KEY`; the driver, the only writer of the run folder, stores them as `videos/<key>.mp4` and
`frames/<key>.png`, which the HTML report links::

    film = EpisodeFilm()
    film.add(obs)                  # every observation of the episode, reset included
    media = film.encode()          # {"video": mp4 bytes, "first_frame": png bytes}, or {} with no frame
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

__all__ = ["FPS", "MEDIA_KEY", "EpisodeFilm", "decode_video", "upright_side_by_side"]

MEDIA_KEY = "_media"  # never stored in episodes.jsonl: the driver takes it out of the record
FPS = 20  # LIBERO's control frequency


def upright_side_by_side(pixels: dict[str, np.ndarray]) -> np.ndarray:
    """The cameras of one observation in one image, left to right, turned upright as LeRobot shows them."""
    return np.concatenate([image[::-1, ::-1] for image in pixels.values()], axis=1)


class EpisodeFilm:
    """The frames of one episode, composed side by side and upright (LIBERO renders upside down)."""

    def __init__(self) -> None:
        self.frames: list[np.ndarray] = []

    def add(self, observation: dict[str, Any]) -> None:
        pixels = observation.get("pixels") or {}
        if pixels:
            self.frames.append(upright_side_by_side(pixels))

    def encode(self) -> dict[str, bytes]:
        if not self.frames:
            return {}
        import cv2

        ok, png = cv2.imencode(".png", cv2.cvtColor(self.frames[0], cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("could not encode the first frame as PNG")
        return {"video": _mp4(self.frames), "first_frame": png.tobytes()}


def _mp4(frames: list[np.ndarray]) -> bytes:
    import av

    height, width = frames[0].shape[:2]
    buffer = io.BytesIO()
    with av.open(buffer, mode="w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=FPS)
        # yuv420p (what every browser plays) needs even sides: pad by one pixel where needed.
        stream.width, stream.height = width + width % 2, height + height % 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            padded = np.pad(frame, ((0, height % 2), (0, width % 2), (0, 0)), mode="edge")
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(padded), format="rgb24")))
        container.mux(stream.encode())
    return buffer.getvalue()


def decode_video(data: bytes) -> list[np.ndarray]:
    """The RGB frames of an MP4 (for tests and checks)."""
    import av

    with av.open(io.BytesIO(data)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
